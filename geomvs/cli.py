"""The ``geomvs`` command line: ``geomvs demo`` runs the main job on the embedded default."""

from __future__ import annotations

import argparse
import logging
import sys
from dataclasses import fields

__all__ = ["main"]


def _demo(args: argparse.Namespace) -> int:
    from geomvs.demo import DemoConfig, run_demo

    config = DemoConfig(**{f.name: getattr(args, f.name) for f in fields(DemoConfig)})
    scores = run_demo(args.out, config, progress=not args.quiet)
    depth, cloud = scores["depth"], scores["point_cloud"]
    print(f"\nplane-sweep reconstruction of synthetic scene {config.seed} "
          f"({config.num_views} views, {config.height}x{config.width}) -> {args.out}")
    print(f"  depth maps : MAE {depth['mae']:.2f} mm, within 2 intervals {depth['within_interval'][2.0]:.1f} %, "
          f"RMSE {depth['rmse']:.2f} mm")
    print(f"  point cloud: {scores['fused_points']} points, accuracy {cloud['accuracy']:.3f} mm, "
          f"completeness {cloud['completeness']:.3f} mm, overall {cloud['overall']:.3f} mm")
    print(f"  outputs    : {args.out}/fused.ply, {args.out}/preview/*.png, {args.out}/scores.json "
          f"({scores['seconds']:.1f} s)")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="geomvs", description=__doc__)
    commands = parser.add_subparsers(dest="command", required=True)

    from geomvs.demo import DemoConfig

    demo = commands.add_parser(
        "demo",
        help="reconstruct a built-in synthetic scene (plane sweep -> fusion -> scores)",
        description="Render a procedural scene, estimate every view's depth by a ZNCC plane sweep, fuse a "
        "point cloud and score it against the exact ground truth.",
    )
    demo.add_argument("--out", default="out/demo", help="output folder (default: out/demo)")
    for field in fields(DemoConfig):
        demo.add_argument(f"--{field.name.replace('_', '-')}", dest=field.name, type=type(field.default),
                          default=field.default, help=f"(default: {field.default})")
    demo.add_argument("--quiet", action="store_true", help="no progress bars")
    demo.set_defaults(run=_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    args = build_parser().parse_args(argv)
    return args.run(args)


if __name__ == "__main__":
    sys.exit(main())
