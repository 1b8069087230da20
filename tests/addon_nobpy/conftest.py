"""Add-on tests that need no bpy: scene specs, placement, camera arithmetic, argument parsing, Ctrl-C handling.
They run wherever the add-on's pure-Python modules import (`pytest -m "not blender"` keeps them)."""
