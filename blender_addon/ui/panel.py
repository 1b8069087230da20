"""The "CNOS" tab of the 3D View sidebar."""

import bpy

from .job import STATUS, selected_meshes

RENDER_SETTINGS = ("views", "samples", "resolution", "lighting", "seed", "units", "device", "depth", "depth_png")
"""The settings drawn in one column, in this order."""


class CNOS_PT_templates(bpy.types.Panel):
    """Onboard CAD models: choose models and settings, preview the cameras, render the template pack."""

    bl_idname = "CNOS_PT_templates"
    bl_label = "CNOS Templates"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "CNOS"

    def draw(self, context):
        settings = context.scene.cnos
        layout = self.layout
        layout.use_property_split = True
        layout.use_property_decorate = False

        layout.row().prop(settings, "source", expand=True)
        if settings.source == "FOLDER":
            layout.prop(settings, "models_dir")
        else:
            count = len(selected_meshes(context))
            layout.label(text=f"{count} mesh object(s) selected", icon="MESH_DATA" if count else "ERROR")
        layout.prop(settings, "obj_ids")

        column = layout.column(align=True)
        for name in RENDER_SETTINGS:
            column.prop(settings, name)
        layout.prop(settings, "output_dir")

        row = layout.row(align=True)
        row.operator("cnos.preview_cameras", icon="CAMERA_DATA")
        row.operator("cnos.clear_preview", text="", icon="X")
        if STATUS.running:
            layout.progress(factor=STATUS.progress, type="BAR", text=STATUS.message)
        else:
            layout.operator("cnos.render_templates", icon="RENDER_STILL")
        layout.operator("cnos.reset_settings", icon="LOOP_BACK")


CLASSES = (CNOS_PT_templates,)
