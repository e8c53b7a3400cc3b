"""Compliant shapes from the motor currents: force estimation and admittance rendering."""
