"""Benchmark of the LiDAR place descriptor: retrieval errors of its pooling variants on the same samples.

The retrieval refinement (unloc_core.place_map) describes a LiDAR scan by the point MLP's features in the
cylinder grid, pooled over rings. This takes a trained checkpoint, builds the map of every frame of the
`--map` drives once per variant (max-pooled rings, averaged rings, both side by side; 256 or 512 axes)
and places every sample of `--queries` with it, so the variants are compared on the same frames and the
same network. A mean far above the median is a few frames placed on another street: the figure the
default is chosen by.

Examples:
  tools/bench/place_descriptors.py --model OUT/model.pt --map OUT/accuracy-train-*.mcap \\
      --queries OUT/accuracy-test.mcap --cache-dir OUT/cache      # after tools/bench/accuracy.py --out OUT
  tools/bench/place_descriptors.py --model DEMO/model.pt --map DEMO/train.mcap --queries DEMO/test.mcap
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

VARIANTS: dict[str, dict[str, int]] = {
    "max 24 rings, 256 axes (version 1)": {"rings": 24, "avg_rings": 0, "dims": 256},
    "max 24 rings, 512 axes": {"rings": 24, "avg_rings": 0, "dims": 512},
    "avg 12 rings, 512 axes": {"rings": 0, "avg_rings": 12, "dims": 512},
    "max 24 + avg 12 rings, 256 axes": {"rings": 24, "avg_rings": 12, "dims": 256},
    "max 24 + avg 12 rings, 512 axes (default)": {"rings": 24, "avg_rings": 12, "dims": 512},
}
FAR_M = 3.0


def lidar_grids(model, pre, files: list[Path], sensor: str, kind: str, cache_dir: Path | None,
                workers: int, quiet: bool):
    """(grids (N, C, rings, sectors) float16, positions (N, 3), quaternions (N, 4)) of every frame
    (`kind` "frames") or sample ("samples") of the files with this sensor."""
    import numpy as np
    import torch

    from unloc_core.place_map import lidar_grid
    from unloc_core.preprocess import preprocess_id
    from unloc_stream.batch.samples import PrepareFactory, load_prepared
    from unloc_stream.progress import Progress

    factory, prep_id = PrepareFactory(pre.cfg.to_dict()), preprocess_id(pre.cfg)
    grids, pos, quat = [], [], []
    for f in files:
        with Progress(f"{f.name} {sensor}: decode + preprocess", unit="frames", enabled=not quiet) as bar:
            groups, inputs, _ = load_prepared(f, [sensor], factory, prep_id, cache_dir, workers, bar,
                                              kind=kind)
        rows = [i for i, x in enumerate(inputs) if sensor in x]
        for b0 in range(0, len(rows), 32):
            chunk = rows[b0 : b0 + 32]
            batch = pre.collate(sensor, [inputs[i][sensor] for i in chunk])
            with torch.no_grad():
                grids.append(lidar_grid(model, batch).half())
        pos += [groups[i].position for i in rows]
        quat += [groups[i].orientation for i in rows]
    if not grids:
        raise SystemExit(f"place_descriptors: no {sensor} frames in {', '.join(str(f) for f in files)}")
    return torch.cat(grids), np.asarray(pos, np.float64), np.asarray(quat, np.float64)


def score_variant(sensor: str, settings, map_grids, map_pos, map_quat, query_grids, query_pos
                  ) -> dict[str, float]:
    """Errors (m) of the queries placed against the map built with these settings."""
    import numpy as np
    import torch

    from unloc_core.place_map import PlaceMap, fit_places, grid_descriptor

    def described(grids: torch.Tensor) -> torch.Tensor:
        return torch.cat([grid_descriptor(grids[b : b + 256].float(), settings)
                          for b in range(0, len(grids), 256)])

    places = fit_places(described(map_grids), map_pos, map_quat, settings.dims)
    pos, _, _ = PlaceMap({sensor: places}, settings).locate(sensor, described(query_grids))
    err = np.linalg.norm(pos - query_pos, axis=1)
    return {"mean_m": float(err.mean()), "median_m": float(np.median(err)), "max_m": float(err.max()),
            "far": int((err > FAR_M).sum()), "count": len(err)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", type=Path, required=True, help="a trained checkpoint (unloc train)")
    ap.add_argument("--map", type=Path, nargs="+", required=True,
                    help="the drives the map is built from (every labelled frame of each LiDAR)")
    ap.add_argument("--queries", type=Path, required=True, help="the drive whose samples are placed")
    ap.add_argument("--sensors", default="", help="LiDARs to compare (default: every LiDAR of the model)")
    ap.add_argument("--cache-dir", type=Path, default=None,
                    help="the prepared-input cache (e.g. the accuracy bench's OUT/cache; default: none)")
    ap.add_argument("--workers", type=int, default=2, help="decoder processes (default 2)")
    ap.add_argument("--json", type=Path, default=None, help="also write the figures to this JSON file")
    ap.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    args = ap.parse_args(argv)

    import torch

    from unloc_core.place_map import MapSettings
    from unloc_core.preprocess import Preprocessor
    from unloc_core.sensors import Modality
    from unloc_stream import load_checkpoint

    started = time.monotonic()
    ckpt = load_checkpoint(args.model)
    model, pre = ckpt.build_model().eval(), Preprocessor(ckpt.config)
    lidars = ckpt.sensor_set.with_modality(Modality.LIDAR)
    sensors = ckpt.sensor_set.resolve_many(args.sensors) if args.sensors else lidars
    if not sensors or any(s not in lidars for s in sensors):
        raise SystemExit(f"place_descriptors: {args.model}: LiDARs to compare: {', '.join(lidars) or 'none'}")
    torch.set_num_threads(max(1, torch.get_num_threads()))
    results: dict[str, dict[str, dict[str, float]]] = {}
    for sensor in sensors:
        m, q = (lidar_grids(model, pre, files, sensor, kind, args.cache_dir, args.workers, args.quiet)
                for files, kind in ((list(args.map), "frames"), ([args.queries], "samples")))
        results[sensor] = {name: score_variant(sensor, MapSettings(**v), *m, q[0], q[1])
                           for name, v in VARIANTS.items()}
    print(f"LiDAR place descriptors: {len(m[0])} map frames, {len(q[0])} queries of {args.queries.name}, "
          f"{time.monotonic() - started:.0f} s")
    print(f"| variant | {' | '.join(f'{s} mean / median / max (m), > {FAR_M:g} m' for s in sensors)} |")
    print("|---|" + "---|" * len(sensors))
    for name in VARIANTS:
        cells = [f"{r['mean_m']:.2f} / {r['median_m']:.2f} / {r['max_m']:.1f}, {r['far']}"
                 for r in (results[s][name] for s in sensors)]
        print(f"| {name} | {' | '.join(cells)} |")
    if args.json is not None:
        args.json.write_text(json.dumps({"model": str(args.model), "queries": str(args.queries),
                                         "results": results}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
