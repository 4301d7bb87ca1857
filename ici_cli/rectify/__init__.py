"""Rectification: pinhole pairs onto row-aligned images, multi-line-scan stacks onto a virtual image
plane parallel to the transport. Maps are computed once per calibration and applied to any number
of images."""
