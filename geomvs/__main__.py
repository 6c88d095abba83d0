"""``python -m geomvs``: the ``geomvs`` command (also what ``torchrun -m geomvs train ...`` runs)."""

import sys

from geomvs.apps.cli import main

if __name__ == "__main__":
    sys.exit(main())
