"""Pure tensor functions for Gaussian moment algebra (no state)."""

from .se import (
    SETerms,
    exp_bilinear_sum,
    pair_indices,
    se_ard_kernel,
    se_moment_match,
)
from .squash import squash, squash_moments

__all__ = [
    "SETerms",
    "exp_bilinear_sum",
    "pair_indices",
    "se_ard_kernel",
    "se_moment_match",
    "squash",
    "squash_moments",
]
