"""The applications built on the geomvs ops: the command line, the demo, the data-set pipeline, scoring, pictures.

- :mod:`geomvs.apps.estimators`: the depth-estimator interface and the registry of estimators and commands.
- :mod:`geomvs.apps.cli`: the ``geomvs`` command (``python -m geomvs``).
- :mod:`geomvs.apps.demo`: the README's main job, a synthetic scene reconstructed and scored end to end.
- :mod:`geomvs.apps.pipeline`: ``predict`` over a data set in the official output layout, and ``fuse``.
- :mod:`geomvs.apps.distributed`: one process or several under ``torchrun``: the device, the process group, rank 0's
  decisions shared with every process.
- :mod:`geomvs.apps.evaluate`: ``evaluate``, point clouds and depth maps against ground truth.
- :mod:`geomvs.apps.visualize`: pictures: previews with colorbars, error panels, point clouds seen obliquely.
- :mod:`geomvs.apps.rendering`: point clouds drawn by a camera: z-buffer splats, normals, shading, orbit cameras.

Nothing under ``geomvs`` outside this package imports it; the ops stay usable without the applications'
dependencies (``pip install geomvs[all]`` installs those).
"""
