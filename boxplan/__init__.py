"""boxplan: learned trajectory planning from 2D object boxes, with safety built in."""

__version__ = "0.1.0"
