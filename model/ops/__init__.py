"""Geometry algorithms written once: rotations, LBS, mesh quantities, surface sampling, local frames, UV maps."""
