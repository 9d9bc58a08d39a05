"""MLRecon: markerless freehand 3D ultrasound as a declarative MCAP stream graph."""

__version__ = "0.1.0"
