"""Array type aliases used in signatures across jaxfusion (defined once, here)."""

from jaxtyping import Array, ArrayLike, Float, PRNGKeyArray, Scalar

__all__ = ["Array", "ArrayLike", "Float", "PRNGKeyArray", "Scalar"]
