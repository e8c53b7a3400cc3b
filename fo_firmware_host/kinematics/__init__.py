"""Kinematics of the Formable Object: mesh, forward and inverse kinematics (DESIGN.md section 5)."""
