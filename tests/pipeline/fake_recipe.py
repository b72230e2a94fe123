"""A stand-in recipe for the sweep tests, following the recipe CLI convention.

``python -m tests.pipeline.fake_recipe --preset P --seed S --out DIR [--no-progress]
[--scale X] [--resume | --overwrite]`` writes ``DIR/config.json`` (with the flags it got)
and ``DIR/metrics.csv`` with the metrics of :func:`fake_metrics`, and exits 1 without metrics
when ``--scale`` is negative.
"""

import argparse
import json
import sys
from pathlib import Path

from pipeline.logging import CSVLogger

STEPS = (0, 10, 20, 30)


def fake_metrics(seed: int, step: int, scale: float) -> dict[str, float]:
    """The metrics the fake recipe logs at ``step``: simple functions of seed and step."""
    return {
        "train/loss": scale * (seed + 1) / (step + 1),
        "eval/return_mean": scale * (step + seed),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--preset", required=True)
    parser.add_argument("--seed", type=int, required=True)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument("--scale", type=float, default=1.0)
    parser.add_argument("--resume", action="store_true")
    parser.add_argument("--overwrite", action="store_true")
    args = parser.parse_args(argv)
    if args.scale < 0:
        print(f"--scale must be non-negative, got {args.scale}", file=sys.stderr)
        return 1
    args.out.mkdir(parents=True, exist_ok=True)
    config = {"preset": args.preset, "seed": args.seed, "scale": args.scale,
              "resume": args.resume, "overwrite": args.overwrite}
    (args.out / "config.json").write_text(json.dumps(config))
    with CSVLogger(args.out / "metrics.csv") as log:
        for step in STEPS:
            log.log(step, fake_metrics(args.seed, step, args.scale))
    return 0


if __name__ == "__main__":
    sys.exit(main())
