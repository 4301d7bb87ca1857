"""Calibration: boards and detection, pinhole cameras and rigs, the multi-line-scan transport.

The core takes detections (arrays) and returns calibrations and reports; reading images and writing
calibration files is the CLI's job (``ici_cli.cli.calibrate``).
"""
