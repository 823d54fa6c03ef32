"""The UNIMAL template as an ``MjSpec``: everything in a robot file except the robot.

Real Unimal-100 files are DERL's ``unimal.xml`` template with the robot pasted into it, so a
generated file must carry the same compiler/option/size settings, default classes, materials,
textures and visual section, or the same joint would get different damping or armature.
The values below are those of the benchmark files (whose
visual section differs from today's DERL template), checked against them by
``tests/robots/test_generate.py``.

``visual=False`` leaves out materials, textures, the light and the visual section (and the
``material`` references of the defaults): the physics is identical and the model compiles
far faster without the textures, which is what the generator's validity checks use.
"""

from __future__ import annotations

import mujoco

# Site classes that only carry the tiny marker size.
MARKER_SITE_CLASSES = (
    "growth_site",
    "torso_growth_site",
    "mirror_growth_site",
    "btm_pos_site",
    "box_face_site",
)

# name, texture (or None), texrepeat+texuniform, reflectance, rgba, emission
_MATERIALS = (
    ("grid", "grid", 0.0, None, None),
    ("hfield", "hfield", 0.0, None, None),
    ("wall", "wall", 0.5, None, None),
    ("platform", "platform", 0.5, None, None),
    ("boundary", "boundary", 0.5, None, None),
    ("jump", "jump", 0.5, None, None),
    ("goal", None, None, (1, 0, 0, 1), None),
    ("food", None, None, (0, 0, 1, 1), 1.0),
    ("self", None, None, (0.7, 0.5, 0.3, 1), None),
    ("self_default", None, None, (0.7, 0.5, 0.3, 1), None),
    ("self_highlight", None, None, (0, 0.5, 0.3, 1), None),
    ("effector", None, None, (0.7, 0.4, 0.2, 1), None),
    ("effector_default", None, None, (0.7, 0.4, 0.2, 1), None),
    ("effector_highlight", None, None, (0, 0.5, 0.3, 1), None),
    ("decoration", None, None, (0.3, 0.5, 0.7, 1), None),
    ("eye", None, None, (0, 0.2, 1, 1), None),
    ("target", None, None, (0.6, 0.3, 0.3, 1), None),
    ("target_default", None, None, (0.6, 0.3, 0.3, 1), None),
    ("target_highlight", None, None, (0.6, 0.3, 0.3, 0.4), None),
    ("site", None, None, (0.5, 0.5, 0.5, 0.3), None),
)

_T = mujoco.mjtTexture
_B = mujoco.mjtBuiltin
_M = mujoco.mjtMark
# name, type, builtin, rgb1, rgb2, width, height, mark, markrgb
_TEXTURES = (
    (
        "grid",
        _T.mjTEXTURE_2D,
        _B.mjBUILTIN_CHECKER,
        (0.1,) * 3,
        (0.1,) * 3,
        300,
        300,
        _M.mjMARK_EDGE,
        (0.2,) * 3,
    ),
    ("hfield", _T.mjTEXTURE_2D, _B.mjBUILTIN_CHECKER, (0.1,) * 3, (0.1,) * 3, 300, 300, None, None),
    (
        "wall",
        _T.mjTEXTURE_2D,
        _B.mjBUILTIN_FLAT,
        (0.9, 0.7, 0),
        (0.9, 0.7, 0),
        300,
        300,
        None,
        None,
    ),
    (
        "platform",
        _T.mjTEXTURE_2D,
        _B.mjBUILTIN_FLAT,
        (0.3, 0, 0.8),
        (0.3, 0, 0.8),
        300,
        300,
        None,
        None,
    ),
    ("boundary", _T.mjTEXTURE_2D, _B.mjBUILTIN_FLAT, (0.3,) * 3, (0.3,) * 3, 300, 300, None, None),
    ("jump", _T.mjTEXTURE_2D, _B.mjBUILTIN_FLAT, (0.3,) * 3, (0.3,) * 3, 300, 300, None, None),
    (
        "skybox",
        _T.mjTEXTURE_SKYBOX,
        _B.mjBUILTIN_FLAT,
        (0.8, 1, 1),
        (0.8, 1, 1),
        800,
        800,
        None,
        None,
    ),
    (
        "ball",
        _T.mjTEXTURE_CUBE,
        _B.mjBUILTIN_CHECKER,
        (0.1,) * 3,
        (0.9,) * 3,
        151,
        151,
        _M.mjMARK_CROSS,
        (1, 1, 1),
    ),
)


def unimal_spec(*, visual: bool = True) -> mujoco.MjSpec:
    """A fresh template spec with an empty worldbody (plus the light when ``visual``).

    ``compiler.degree`` is on, so joint ranges are given in degrees as in the real files.
    ``compiler.savecompiled`` is off so that ``to_xml`` writes the values we set at full
    precision (with it on, MuJoCo rounds to 6 significant digits, e.g. 60 deg -> 1.0472 rad).
    """
    spec = mujoco.MjSpec()
    spec.modelname = "unimal"
    spec.compiler.degree = True
    spec.compiler.savecompiled = False
    spec.option.timestep = 0.005
    spec.option.disableflags |= mujoco.mjtDisableBit.mjDSBL_FILTERPARENT
    spec.njmax = 2000
    spec.nconmax = 500
    _add_defaults(spec, visual)
    if visual:
        _add_assets(spec)
        _set_visual(spec)
        spec.worldbody.add_light(
            type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL,
            pos=[0, 0, 1],
            diffuse=[1, 1, 1],
            specular=[0.1, 0.1, 0.1],
            exponent=1,
        )
    return spec


def set_filterparent(spec: mujoco.MjSpec, enabled: bool) -> None:
    """Switch parent-child contact filtering (disabled in robot files, enabled for training)."""
    bit = int(mujoco.mjtDisableBit.mjDSBL_FILTERPARENT)
    if enabled:
        spec.option.disableflags &= ~bit
    else:
        spec.option.disableflags |= bit


def _add_defaults(spec: mujoco.MjSpec, visual: bool) -> None:
    main = spec.default
    main.actuator.ctrlrange = [-1, 1]
    main.actuator.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
    main.geom.type = mujoco.mjtGeom.mjGEOM_CAPSULE
    main.geom.condim = 3
    main.geom.friction = [0.7, 0.1, 0.1]
    if visual:
        main.geom.material = "self"

    hinge = mujoco.mjtJoint.mjJNT_HINGE
    limited = mujoco.mjtLimited.mjLIMITED_TRUE
    # name: damping, stiffness, armature, range (None = keep the MuJoCo default)
    joints = {
        "normal_joint": (1.0, 1.0, 1.0, (-120, 120)),
        "walker_joint": (0.2, 1.0, 0.01, (-120, 120)),
        "stiff_joint": (5.0, 10.0, 0.01, None),
    }
    for name, (damping, stiffness, armature, range_) in joints.items():
        joint = spec.add_default(name, main).joint
        joint.type = hinge
        joint.damping[0] = damping
        joint.stiffness[0] = stiffness
        joint.armature = armature
        joint.limited = limited
        if range_ is not None:
            joint.range = list(range_)
        joint.solimp_limit[:3] = [0, 0.99, 0.01]
    free = spec.add_default("free", main).joint
    free.limited = mujoco.mjtLimited.mjLIMITED_FALSE
    free.damping[0] = 0
    free.armature = 0
    free.stiffness[0] = 0

    for name in MARKER_SITE_CLASSES:
        spec.add_default(name, main).site.size = [1e-6, 1e-6, 1e-6]
    imu = spec.add_default("imu_vel", main).site
    imu.type = mujoco.mjtGeom.mjGEOM_BOX
    imu.size[0] = 0.05
    imu.rgba = [1, 0, 0, 1]
    touch = spec.add_default("touch_site", main).site
    touch.group = 3
    touch.rgba = [0, 0, 1, 0.3]
    food = spec.add_default("food_site", main).site
    food.size[0] = 0.15
    if visual:
        food.material = "food"


def _add_assets(spec: mujoco.MjSpec) -> None:
    rgb_role = mujoco.mjtTextureRole.mjTEXROLE_RGB
    for name, texture, reflectance, rgba, emission in _MATERIALS:
        mat = spec.add_material(name=name)
        if texture is not None:
            mat.textures[rgb_role] = texture
            mat.texrepeat = [1, 1]
            mat.texuniform = True
            mat.reflectance = reflectance
        if rgba is not None:
            mat.rgba = list(rgba)
        if emission is not None:
            mat.emission = emission
    spec.add_material(name="ball").textures[rgb_role] = "ball"
    for name, type_, builtin, rgb1, rgb2, width, height, mark, markrgb in _TEXTURES:
        tex = spec.add_texture(name=name, type=type_, builtin=builtin, width=width, height=height)
        tex.rgb1 = list(rgb1)
        tex.rgb2 = list(rgb2)
        if mark is not None:
            tex.mark = mark
            tex.markrgb = list(markrgb)


def _set_visual(spec: mujoco.MjSpec) -> None:
    spec.visual.headlight.ambient = [0.4, 0.4, 0.4]
    spec.visual.headlight.diffuse = [0.8, 0.8, 0.8]
    spec.visual.headlight.specular = [0.1, 0.1, 0.1]
    spec.visual.map.znear = 0.01
    spec.visual.quality.shadowsize = 2048
