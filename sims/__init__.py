"""Simulators for acmpc closed loops (these modules import pybullet; the acmpc library does not)."""
