"""Thin hardware control for the goniometric rig (GRBL arms, cameras, capture sessions).

Imports no JAX at module level. The drivers arrive with the rig issue; this package exists so the
layout of DESIGN.md is in place.
"""
