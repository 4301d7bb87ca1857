"""ici: inline computational imaging, orthogonal stereo and parking vacancy from inspection cameras.

The package is layered so that the core never touches click or the file system:

* ``ici_cli.cameras``  camera models (pinhole + OpenCV distortion, multi-line-scan with transport)
* ``ici_cli.simulate`` ray-cast renderers that make captures with ground truth
* ``ici_cli.io``       readers and writers (stacks, maps, calibration files, manifests, atomic writes)
* ``ici_cli.cli``      the ``ici`` command: parses, reports, maps errors to exit codes
"""

__version__ = "0.2.0"
