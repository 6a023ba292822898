"""attitude-rig fusion layer: attitude conventions, rig motion, file formats, metrics and the filter.

The lowest layer: imports nothing else of ours.
"""
