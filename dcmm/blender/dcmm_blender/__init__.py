"""DCMM for Blender: fill motion through the animator's own keyframes with a running ``dcmm serve``.

Install the zip that ``dcmm blender-addon --out dcmm_blender.zip`` writes (Preferences > Add-ons >
Install from Disk), start ``dcmm serve``, and use the sidebar tab "DCMM" of the 3D view. The
add-on needs no PyTorch: it sends poses over loopback HTTP with the server's token.
"""

bl_info = {
    "name": "DCMM motion in-betweening",
    "author": "DCMM",
    "version": (0, 1, 0),
    "blender": (4, 2, 0),
    "location": "3D View > Sidebar > DCMM",
    "description": "Generate motion through your keyframes with a DCMM server (dcmm serve)",
    "category": "Animation",
}

if "bpy" in locals():  # script reload (F3 > Reload Scripts)
    import importlib

    importlib.reload(client)  # noqa: F821
    importlib.reload(posing)  # noqa: F821
    importlib.reload(operators)  # noqa: F821
else:
    from . import client, operators, posing  # noqa: F401

import bpy


class DCMMPreferences(bpy.types.AddonPreferences):
    bl_idname = __package__

    server_url: bpy.props.StringProperty(name="Server", default=client.DEFAULT_URL,
                                         description="address of `dcmm serve` (loopback)")
    token: bpy.props.StringProperty(name="Token", default="", subtype="PASSWORD",
                                    description="the token `dcmm serve` printed; empty: read the server's token "
                                                "file (~/.config/dcmm/server-PORT.json, or server-ADDRESS-PORT.json)")

    def draw(self, context):
        self.layout.prop(self, "server_url")
        self.layout.prop(self, "token")


class DCMMSettings(bpy.types.PropertyGroup):
    method: bpy.props.EnumProperty(
        name="Search", default="precise", description="the key-pose search of Generate and of Transition",
        items=[("precise", "Precise", "best keys, slowest"), ("fast", "Fast", "no detail code"),
               ("paper", "Paper", "one CMA-ES run (the paper's method)")])
    max_iter: bpy.props.IntProperty(name="Iterations", default=300, min=1, max=2000)
    cleanup: bpy.props.BoolProperty(name="Foot clean-up", default=False,
                                    description="pin planted feet (before the keys are met: the keys still hold)")
    seed: bpy.props.IntProperty(name="Seed", default=0, min=0, description="same seed, same motion")
    target: bpy.props.PointerProperty(name="Into", type=bpy.types.Action,
                                      description="the action a transition goes into (from the active action's end)")


class VIEW3D_PT_dcmm(bpy.types.Panel):
    bl_label = "DCMM"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "DCMM"

    def draw(self, context):
        s = context.scene.dcmm
        col = self.layout.column()
        col.prop(s, "method")
        col.prop(s, "max_iter")
        col.prop(s, "cleanup")
        col.prop(s, "seed")
        col.operator(operators.ANIM_OT_dcmm_fill_keys.bl_idname, icon="IPO_BEZIER")
        col.operator(operators.ANIM_OT_dcmm_sample.bl_idname, icon="ARMATURE_DATA")
        col.separator()
        col.prop(s, "target")
        col.operator(operators.ANIM_OT_dcmm_transition.bl_idname, icon="NLA")


CLASSES = (DCMMPreferences, DCMMSettings, operators.ANIM_OT_dcmm_fill_keys, operators.ANIM_OT_dcmm_sample,
           operators.ANIM_OT_dcmm_transition, VIEW3D_PT_dcmm)


def register():
    for c in CLASSES:
        bpy.utils.register_class(c)
    bpy.types.Scene.dcmm = bpy.props.PointerProperty(type=DCMMSettings)


def unregister():
    del bpy.types.Scene.dcmm
    for c in reversed(CLASSES):
        bpy.utils.unregister_class(c)
