"""The simulated rig: a bench of plants and clutter (world.py), and simulated
camera, gimbal and zoom backends (devices.py) that implement the rig interfaces."""
