"""The rig: camera, gimbal and zoom behind small interfaces, a simulated
backend beside each real one, calibration, and the data-collection tools.

``rig`` is the bottom layer: it never imports ``selfcam_jax`` or ``scheduler``.
"""
