"""LiveMap core: trace format and frame sources, geometry, configuration (docs/design.md, "Layout")."""

__version__ = "0.1.0"
