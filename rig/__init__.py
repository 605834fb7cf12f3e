"""The rig: camera (``cameras/``), gimbal and zoom behind small interfaces, a
simulated backend beside each real one (``sim/``), calibration
(``calibration/``) and the SIFT offset labeller (``offsets.py``).

``rig`` is the bottom layer: it imports only ``validation`` and never
``selfcam_data``, ``selfcam_jax`` or ``scheduler``.
"""
