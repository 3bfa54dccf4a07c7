"""The live system over Zenoh: sessions, wire, replay, worker, recorder, pipeline, view."""
