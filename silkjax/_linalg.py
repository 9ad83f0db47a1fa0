"""Closed-form small linear algebra shared by the batched kernels (private)."""

from __future__ import annotations

from jax import Array


def adjugate_sym3(a: Array, b: Array, c: Array, d: Array, e: Array, f: Array):
    """Adjugate and determinant of the symmetric 3×3 matrices ``[[a, b, c], [b, d, e], [c, e, f]]``
    (entries broadcast elementwise). Returns the upper-triangle entries of the adjugate
    ``(A, B, C, E, F, I)`` (the inverse times det) and ``det``."""
    A = d * f - e * e
    B = c * e - b * f
    C = b * e - c * d
    E = a * f - c * c
    F = b * c - a * e
    I = a * d - b * b
    return (A, B, C, E, F, I), a * A + b * B + c * C
