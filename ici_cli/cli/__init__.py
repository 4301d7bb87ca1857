"""The ``ici`` command line: parses options, calls the core, reports, maps errors to exit codes.

Command modules import only click at module level; NumPy, OpenCV and Open3D are imported inside
the command functions so that ``ici --help`` stays fast.
"""
