"""Plain bpy functions with no UI: viewpoints, camera maths, model import, rendering, pack writing."""
