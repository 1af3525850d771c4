"""avapp: driver assistance for a 1:10 scale autonomous car."""

__version__ = "0.1.0"
