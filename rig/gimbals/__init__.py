"""Gimbals by role: the interface every backend keeps (base.py), the serial line
the real boards share (serial_link.py), and the GRBL 1.1 and sketch backends."""
