"""dloctl: closed-loop shape control of deformable linear objects with the static Cosserat rod model."""

__version__ = "0.1.0"
