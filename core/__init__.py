"""debris-twin engine: drone survey to semantic digital twin, debris volumes and wind-borne risk.

Blender-free; the add-on reaches it by relative import, so modules here import each other
relatively and keep heavy imports (scipy, matplotlib) inside the functions that need them.
"""

__version__ = "0.1.0"
