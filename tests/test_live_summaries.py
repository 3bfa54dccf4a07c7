"""The summaries replay, record and localize print for a reader, from their JSON summaries."""

from __future__ import annotations

from unloc_stream.live.summaries import record_text, replay_text, status_text, worker_text


def test_replay_summary_names_count_size_topics_time_and_lateness() -> None:
    summary = {"messages": 5800, "bytes": 160_169_198, "per_topic": {"/radar": 78, "/mono_left": 222},
               "passes": 1, "max_late_ms": 3.25, "wall_s": 11.04, "preloaded_bytes": None}
    assert replay_text(summary, "test.mcap") == ("replay test.mcap: 5800 messages (160.2 MB) on 2 topics in "
                                                 "11.0 s; at most 3.2 ms behind the recorded pace")
    looped = replay_text({**summary, "passes": 3, "preloaded_bytes": 90_000_000}, "t.mcap")
    assert looped.endswith("; 3 passes; at most 3.2 ms behind the recorded pace; 90.0 MB preloaded")


def test_record_summary_says_what_was_not_written_and_why() -> None:
    summary = {"messages": 6261, "bytes": 160_169_198, "per_topic": {"/radar": 78},
               "latency_ms": {"p50": 0.6485, "p99": 53.14, "count": 6261}, "bad_attachments": 0,
               "no_schema": 0, "rejected": 0, "writer": "normal priority", "max_waiting": 7}
    assert record_text(summary, "poses.mcap") == (
        "record poses.mcap: 6261 messages (160.2 MB) on 1 topic; publish -> write p50 0.6 ms, p99 53.1 ms; "
        "at most 7 waiting to be written; written at normal priority")
    lines = record_text({**summary, "no_schema": 4, "rejected": 1, "latency_ms": {}}, "p.mcap").splitlines()
    assert "p50 -, p99 -" in lines[0]
    assert lines[1] == ("  not written: 4 whose schema no publisher announced, 1 that the MCAP writer "
                        "refused (the first of each kind is above)")


def test_worker_summary_lists_each_sensor_and_why_no_pose_came() -> None:
    status = {"name": "w1", "estimates_published": 224, "predictions_skipped": 176,
              "latency_ms": {"p50": 48.72, "p95": 90.47, "count": 224},
              "sensors_selected": ["velodyne_left", "radar"], "message": "using velodyne_left, radar",
              "sensors": {"velodyne_left": {"frames_in": 223, "frames_used": 223, "dropped_stale": 0,
                                            "bad_payloads": 1},
                          "radar": {"frames_in": 78, "frames_used": 70, "dropped_stale": 8,
                                    "bad_payloads": 0}}}
    lines = worker_text(status).splitlines()
    assert lines[0] == ("localize w1: 224 estimates (pacing frames skipped 176); frame -> estimate "
                        "p50 48.7 ms, p95 90.5 ms; selected velodyne_left, radar")
    assert lines[1].split() == ["velodyne_left", "frames", "in", "223", "used", "223", "stale", "0",
                                "bad", "1"]
    assert lines[2].split()[-4:] == ["stale", "8", "bad", "0"]
    idle = worker_text({**status, "estimates_published": 0, "sensors": {}, "latency_ms": {"count": 0},
                        "message": "no selected sensor is alive"})
    assert idle.splitlines()[-1] == "  no pose was published: no selected sensor is alive"


def test_status_text_gives_state_estimates_and_each_sensor_alive_or_gone() -> None:
    status = {"name": "w1", "model_id": "sha256:0248", "uptime_s": 15.8, "state": "degraded",
              "message": "using velodyne_left; gone: radar", "estimates_published": 207,
              "predictions_skipped": 170, "latency_ms": {"p50": 50.85, "p95": 92.54, "count": 207},
              "sensors_selected": ["velodyne_left", "radar"], "fusion": "mean",
              "sensors": {"velodyne_left": {"frames_in": 207, "frames_used": 206, "dropped_stale": 0,
                                            "bad_payloads": 0, "alive": True},
                          "radar": {"frames_in": 75, "frames_used": 75, "dropped_stale": 0,
                                    "bad_payloads": 0, "alive": False}}}
    lines = status_text(status).splitlines()
    assert lines[0] == "worker w1 (model sha256:0248, up 16 s): degraded: using velodyne_left; gone: radar"
    assert lines[1] == ("  207 estimates (pacing frames skipped 170); frame -> estimate p50 50.9 ms, "
                        "p95 92.5 ms; selected velodyne_left, radar")
    assert lines[2].split()[:4] == ["velodyne_left", "alive", "frames", "in"]
    assert lines[3].split()[:2] == ["radar", "gone"]
    assert lines[4] == "  fusion: mean"
