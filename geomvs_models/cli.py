"""The ``geomvs`` command with the learned estimators of this package (``--estimator transmvsnet``).

The geometry package's command line cannot import the models (``geomvs`` never imports
``geomvs_models``), so the installed ``geomvs`` command starts here and hands its estimators over.
"""

from __future__ import annotations

import argparse
import sys

from geomvs.cli import main as geomvs_main

__all__ = ["main"]


def _transmvsnet(args: argparse.Namespace):
    from geomvs_models.inference import transmvsnet_estimator

    return transmvsnet_estimator(args.checkpoint)


def main(argv: list[str] | None = None) -> int:
    return geomvs_main(argv, estimators={"transmvsnet": _transmvsnet})


if __name__ == "__main__":
    sys.exit(main())
