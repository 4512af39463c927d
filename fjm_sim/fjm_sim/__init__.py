"""Flexible-joint manipulator plant (eq. 7), encoder model and the real-time sim node."""
