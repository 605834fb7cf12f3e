"""Calibration: the pan-tilt geometry (``geometry.py``), a rig's calibration
and its pixel-offset → gimbal-degrees conversions (``model.py``), making one
from chessboard views (``fit.py`` for photos, ``sweep.py`` on the rig), and
how well each conversion recentres (``recentring.py``)."""
