"""Kinematics of the Formable Object: mesh, forward and inverse kinematics (docs/kinematics.md)."""
