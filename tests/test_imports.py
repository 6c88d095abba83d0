"""What importing geomvs costs, checked in fresh processes: the ops load no model code and no optional extra."""

import subprocess
import sys
import textwrap

import pytest


def _run(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, timeout=120)


def test_import_geomvs_loads_neither_models_nor_optional_packages():
    result = _run("""
        import sys
        import geomvs, geomvs.io, geomvs.metrics, geomvs.precision, geomvs.checks
        heavy = ("geomvs_models", "geomvs.apps", "trimesh", "scipy", "skimage", "imageio", "PIL", "matplotlib")
        print(sorted(name for name in heavy if name in sys.modules))
    """)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "[]"


@pytest.mark.parametrize(
    ("blocked", "call", "extra"),
    [
        # write_ply is numpy alone; reading a PLY needs trimesh.
        ("trimesh", "import tempfile; from geomvs.io import read_ply_points; "
         "f = tempfile.NamedTemporaryFile(suffix='.ply'); read_ply_points(f.name)", "io"),
        ("scipy", "import numpy as np; from geomvs.metrics import fscore; fscore(np.ones((2, 3)), np.ones((2, 3)), "
         "threshold=1.0)", "eval"),
        ("imageio", "import geomvs.data", "io"),
        ("skimage", "import geomvs.synthetic; geomvs.synthetic.random_scene(0)", "synthetic"),
        ("matplotlib", "import numpy as np; from geomvs.apps.visualize import Panel, render_panels; "
         "render_panels([Panel('image', np.zeros((2, 2, 3), np.uint8))])", "io"),
    ],
)
def test_a_missing_extra_is_named(blocked, call, extra):
    result = _run(f"""
        import sys
        sys.modules[{blocked!r}] = None  # as if it were not installed
        {call}
    """)
    assert result.returncode != 0
    assert f"{blocked} is needed for" in result.stderr and f"pip install 'geomvs[{extra}]'" in result.stderr
