"""Attitude estimators (see :mod:`vision.pipeline` for the public entry points).

Modules: ``base`` (settings, measurement, protocol), ``geometry`` (back-projection, DLT, eq. 40, Kabsch, ray
casting), ``posefit`` (robust joint reprojection fit), ``skeleton_methods`` (paper, dlt, kabsch,
reprojection), ``surface`` (many-point surface tracking). Kept import-free so that the submodules can be
imported individually without cycles.
"""

__all__: list[str] = []
