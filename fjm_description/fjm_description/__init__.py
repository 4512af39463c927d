"""Flexible-joint manipulator: plant and gain configuration, typed loader, URDF."""
