"""The seven visual factors of DMC Remastered, redrawn in place on a compiled dm_control model.

DMC Remastered (Grigsby and Qi, 2020; DRP supplementary Sec. 10.2.1) draws seven factors per
episode: background, floor texture, robot body colour, target colour, floor reflectance, camera
pose and lighting. Here they are applied to the already compiled ``MjModel`` (no XML rebuild):
``geom_rgba``/``site_rgba``, ``mat_reflectance``, ``tex_data`` (re-uploaded to the GL context),
light and headlight fields, and camera ``pos/quat`` (fixed cameras) and ``pos0/mat0`` (tracking
cameras). A factor that is not varied is restored to the model's original value at every reset,
so an episode's look depends only on (seed, vary).

Each factor draws from its own generator ``default_rng([seed, factor index])``: switching one
factor off leaves the draws of the others unchanged.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from drp_envs.dmc.textures import TextureSource, random_colour, texture_view, upload_textures
from drp_envs.dmc.textures import write_texture as _write_texture

FACTORS: tuple[str, ...] = (
    "background",
    "floor",
    "body",
    "target",
    "reflectance",
    "camera",
    "light",
)

# Factors a domain keeps fixed by default. IPV (which DRP follows) keeps Hopper's camera fixed.
DOMAIN_FIXED_FACTORS: dict[str, tuple[str, ...]] = {"hopper": ("camera",)}

# Ranges, in the spirit of DMC Remastered (which samples each factor uniformly per episode).
BODY_COLOUR_RANGE = (0.05, 0.95)  # RGB of each body material group, uniform per channel
TARGET_COLOUR_RANGE = (0.05, 0.95)  # RGB of target/object geoms and target sites
REFLECTANCE_RANGE = (0.0, 0.5)  # floor mat_reflectance (dm_control's grid default is 0.2)
CAMERA_POSITION_JITTER = 0.25  # metres, uniform offset per axis of the camera position
CAMERA_ROTATION_JITTER = 10.0  # degrees, rotation about a uniformly random axis
CAMERA_FOVY_JITTER = 5.0  # degrees added to the vertical field of view
LIGHT_DIRECTION_JITTER = 0.6  # added per axis to the unit light direction, then renormalised
LIGHT_MIN_DOWNWARD = 0.3  # lights keep pointing down: dir_z <= -this before normalising
LIGHT_DIFFUSE_RANGE = (0.3, 1.0)  # grey level of each light's diffuse colour
LIGHT_AMBIENT_RANGE = (0.0, 0.3)  # grey level of each light's ambient colour
LIGHT_TINT = 0.15  # per-channel multiplicative tint of diffuse colours, uniform +-this
HEADLIGHT_AMBIENT_RANGE = (0.1, 0.5)  # grey ambient of the headlight (dm_control default 0.4)
HEADLIGHT_DIFFUSE_RANGE = (0.3, 0.9)  # grey diffuse of the headlight (dm_control default 0.8)

_TARGET_WORD = "target"


def parse_vary(vary: str | Iterable[str] | None, domain: str | None = None) -> tuple[str, ...]:
    """Factor names to vary, in FACTORS order.

    ``"all"`` is every factor; ``None`` is none; ``"default"`` is every factor except those the
    domain keeps fixed (Hopper's camera); otherwise a factor name or an iterable of them.

    Raises:
        ValueError: for a name that is not one of :data:`FACTORS`.
    """
    if vary is None:
        return ()
    if isinstance(vary, str):
        if vary == "all":
            return FACTORS
        if vary == "default":
            fixed = DOMAIN_FIXED_FACTORS.get(domain or "", ())
            return tuple(f for f in FACTORS if f not in fixed)
        vary = (vary,)
    names = list(vary)
    unknown = [n for n in names if n not in FACTORS]
    if unknown:
        raise ValueError(
            f"unknown visual factor(s) {unknown}; valid factors are {list(FACTORS)} "
            "(or 'all', 'default', None)"
        )
    return tuple(f for f in FACTORS if f in names)


def _name(model: mujoco.MjModel, obj: mujoco.mjtObj, i: int) -> str:
    return mujoco.mj_id2name(model, obj, i) or ""


def _actuated_roots(model: mujoco.MjModel) -> set[int]:
    """Root bodies (children of the world) whose kinematic tree holds an actuated part."""
    trn = mujoco.mjtTrn
    bodies: set[int] = set()
    for a in range(model.nu):
        kind, obj = int(model.actuator_trntype[a]), int(model.actuator_trnid[a, 0])
        if kind in (trn.mjTRN_JOINT, trn.mjTRN_JOINTINPARENT):
            bodies.add(int(model.jnt_bodyid[obj]))
        elif kind == trn.mjTRN_TENDON:
            start = int(model.tendon_adr[obj])
            for w in range(start, start + int(model.tendon_num[obj])):
                if model.wrap_type[w] == mujoco.mjtWrap.mjWRAP_JOINT:
                    bodies.add(int(model.jnt_bodyid[model.wrap_objid[w]]))
                elif model.wrap_type[w] == mujoco.mjtWrap.mjWRAP_SITE:
                    bodies.add(int(model.site_bodyid[model.wrap_objid[w]]))
        elif kind in (trn.mjTRN_SITE, trn.mjTRN_SLIDERCRANK):
            bodies.add(int(model.site_bodyid[obj]))
        elif kind == trn.mjTRN_BODY:
            bodies.add(obj)
    return {int(model.body_rootid[b]) for b in bodies if b != 0}


def _group_by_material(model: mujoco.MjModel, geoms: list[int]) -> list[np.ndarray]:
    """Geoms grouped by material (geoms without one form their own group), in id order."""
    groups: dict[int, list[int]] = {}
    for g in geoms:
        groups.setdefault(int(model.geom_matid[g]), []).append(g)
    return [np.array(groups[k], dtype=np.int64) for k in sorted(groups)]


def _material_textures(model: mujoco.MjModel, materials: Iterable[int]) -> set[int]:
    tex: set[int] = set()
    for m in materials:
        tex.update(int(t) for t in np.atleast_1d(model.mat_texid[m]) if t >= 0)
    return tex


@dataclass(frozen=True)
class SceneParts:
    """Which model elements each factor touches, found from names, bodies and actuators.

    - floor: world-body planes (``floor``/``ground``, manipulator walls), their materials and
      2D textures.
    - background: skybox textures, plus textures of other static world geoms (manipulator's
      backdrop) that are not floor textures.
    - body: geoms of every tree that holds an actuated joint/tendon/site (the robot), grouped by
      material so that, e.g., ``self`` and ``effector`` parts get distinct colours.
    - target: geoms and sites named or textured ``target*``, and geoms of unactuated trees
      (balls, boxes, finger's spinner).
    - foreground: body and target geoms and target sites (the segmentation mask).
    - scenery: other static world geoms (rails, arena walls, decorations), never varied.
    """

    floor_geoms: tuple[int, ...]
    floor_materials: tuple[int, ...]
    floor_textures: tuple[int, ...]
    background_textures: tuple[int, ...]
    body_groups: tuple[np.ndarray, ...]
    target_groups: tuple[np.ndarray, ...]
    target_sites: tuple[int, ...]
    scenery_geoms: tuple[int, ...] = ()

    @property
    def body_geoms(self) -> np.ndarray:
        return np.concatenate(self.body_groups) if self.body_groups else np.zeros(0, np.int64)

    @property
    def target_geoms(self) -> np.ndarray:
        groups = self.target_groups
        return np.concatenate(groups) if groups else np.zeros(0, np.int64)

    @classmethod
    def from_model(cls, model: mujoco.MjModel) -> SceneParts:
        obj = mujoco.mjtObj
        roots = _actuated_roots(model)

        def is_target(g: int) -> bool:
            mat = int(model.geom_matid[g])
            mat_name = _name(model, obj.mjOBJ_MATERIAL, mat) if mat >= 0 else ""
            return _TARGET_WORD in _name(model, obj.mjOBJ_GEOM, g) or mat_name.startswith(
                _TARGET_WORD
            )

        floor, scenery, body, target = [], [], [], []
        for g in range(model.ngeom):
            b = int(model.geom_bodyid[g])
            if is_target(g):
                target.append(g)
            elif b == 0:
                plane = int(model.geom_type[g]) == mujoco.mjtGeom.mjGEOM_PLANE
                (floor if plane else scenery).append(g)
            elif not roots or int(model.body_rootid[b]) in roots:
                body.append(g)
            else:
                target.append(g)
        shared = {int(model.geom_matid[g]) for g in scenery + body + target}
        floor_mats = sorted({int(model.geom_matid[g]) for g in floor} - {-1} - shared)
        floor_tex = sorted(
            t
            for t in _material_textures(model, floor_mats)
            if int(model.tex_type[t]) == mujoco.mjtTexture.mjTEXTURE_2D
        )
        scenery_mats = {int(model.geom_matid[g]) for g in scenery} - {-1}
        skybox = {
            t for t in range(model.ntex) if model.tex_type[t] == mujoco.mjtTexture.mjTEXTURE_SKYBOX
        }
        background = sorted((skybox | _material_textures(model, scenery_mats)) - set(floor_tex))
        sites = tuple(
            s for s in range(model.nsite) if _TARGET_WORD in _name(model, obj.mjOBJ_SITE, s)
        )
        return cls(
            floor_geoms=tuple(floor),
            floor_materials=tuple(floor_mats),
            floor_textures=tuple(floor_tex),
            background_textures=tuple(background),
            body_groups=tuple(_group_by_material(model, body)),
            target_groups=tuple(_group_by_material(model, target)),
            target_sites=sites,
            scenery_geoms=tuple(scenery),
        )


def _unit(v: np.ndarray) -> np.ndarray:
    return v / max(float(np.linalg.norm(v)), 1e-9)


def _axis_angle_quat(axis: np.ndarray, degrees: float) -> np.ndarray:
    quat = np.zeros(4)
    mujoco.mju_axisAngle2Quat(quat, _unit(axis), np.deg2rad(degrees))
    return quat


class VisualRandomizer:
    """Redraws the chosen visual factors of a dm_control ``Physics`` in place.

    Args:
        physics: the dm_control physics whose model is edited (compiled once, never rebuilt).
        vary: factor names to vary (see :func:`parse_vary`); the others keep the model's look.
        textures_dir: optional folder of png/jpg images used instead of procedural textures.
        domain: the suite domain, for its default factors (Hopper keeps its camera fixed).
    """

    def __init__(
        self,
        physics: Any,
        vary: str | Iterable[str] | None = "default",
        textures_dir: str | Path | None = None,
        domain: str | None = None,
    ) -> None:
        self.physics = physics
        self.vary = parse_vary(vary, domain)
        self.textures = TextureSource(textures_dir)
        model = physics.model.ptr
        self.model = model
        self.parts = SceneParts.from_model(model)
        self._defaults = {
            name: getattr(model, name).copy()
            for name in (
                "geom_rgba",
                "site_rgba",
                "mat_reflectance",
                "cam_pos",
                "cam_quat",
                "cam_pos0",
                "cam_mat0",
                "cam_fovy",
                "light_dir",
                "light_dir0",
                "light_diffuse",
                "light_ambient",
            )
        }
        head = model.vis.headlight
        self._headlight = (np.array(head.ambient), np.array(head.diffuse))
        edited = self.parts.floor_textures + self.parts.background_textures
        self._texture_defaults = {t: texture_view(model, t).copy() for t in edited}
        self._dirty: set[int] = set()  # textures whose GPU copy differs from the defaults

    @property
    def foreground_geoms(self) -> np.ndarray:
        """Geom ids of the agent and the target objects (the foreground mask)."""
        return np.union1d(self.parts.body_geoms, self.parts.target_geoms).astype(np.int64)

    @property
    def foreground_sites(self) -> tuple[int, ...]:
        return self.parts.target_sites

    def apply(self, seed: int) -> dict[str, Any]:
        """Restore the defaults, then redraw every varied factor from ``seed``: the draws."""
        model = self.model
        for name, value in self._defaults.items():
            getattr(model, name)[...] = value
        model.vis.headlight.ambient[:] = self._headlight[0]
        model.vis.headlight.diffuse[:] = self._headlight[1]
        draws: dict[str, Any] = {}
        changed: set[int] = set()
        for index, factor in enumerate(FACTORS):
            if factor in self.vary:
                rng = np.random.default_rng([int(seed), index])
                draws[factor] = getattr(self, f"_draw_{factor}")(rng, changed)
        restore = (self._dirty - changed) & set(self._texture_defaults)
        for t in restore:
            texture_view(model, t)[...] = self._texture_defaults[t]
        upload_textures(self.physics, sorted(changed | restore))
        self._dirty = changed
        return draws

    # -- one method per factor; each returns a small record of what it drew ------------------

    def _write_textures(
        self, rng: np.random.Generator, tex_ids: tuple[int, ...], changed: set[int]
    ) -> list[str]:
        kinds = []
        for t in tex_ids:
            kind, image = self.textures.draw(rng)
            _write_texture(self.model, t, [image])
            changed.add(t)
            kinds.append(kind)
        return kinds

    def _draw_background(self, rng: np.random.Generator, changed: set[int]) -> dict[str, Any]:
        return {"textures": self._write_textures(rng, self.parts.background_textures, changed)}

    def _draw_floor(self, rng: np.random.Generator, changed: set[int]) -> dict[str, Any]:
        if self.parts.floor_textures:
            return {"textures": self._write_textures(rng, self.parts.floor_textures, changed)}
        colour = random_colour(rng)  # an untextured floor: recolour it instead
        for g in self.parts.floor_geoms:
            self.model.geom_rgba[g, :3] = colour
        return {"colour": colour.tolist()}

    def _colour_groups(
        self, rng: np.random.Generator, groups: tuple[np.ndarray, ...], low_high: tuple
    ) -> list[list[float]]:
        colours = []
        for geoms in groups:
            colour = rng.uniform(*low_high, 3)
            self.model.geom_rgba[geoms, :3] = colour
            colours.append(colour.tolist())
        return colours

    def _draw_body(self, rng: np.random.Generator, changed: set[int]) -> dict[str, Any]:
        return {"colours": self._colour_groups(rng, self.parts.body_groups, BODY_COLOUR_RANGE)}

    def _draw_target(self, rng: np.random.Generator, changed: set[int]) -> dict[str, Any]:
        colours = self._colour_groups(rng, self.parts.target_groups, TARGET_COLOUR_RANGE)
        if self.parts.target_sites:
            colour = rng.uniform(*TARGET_COLOUR_RANGE, 3)
            self.model.site_rgba[list(self.parts.target_sites), :3] = colour
            colours.append(colour.tolist())
        return {"colours": colours}

    def _draw_reflectance(self, rng: np.random.Generator, changed: set[int]) -> dict[str, Any]:
        values = rng.uniform(*REFLECTANCE_RANGE, len(self.parts.floor_materials))
        self.model.mat_reflectance[list(self.parts.floor_materials)] = values
        return {"values": values.tolist()}

    def _draw_camera(self, rng: np.random.Generator, changed: set[int]) -> dict[str, Any]:
        model = self.model
        offsets, angles = [], []
        for c in range(model.ncam):
            offset = rng.uniform(-CAMERA_POSITION_JITTER, CAMERA_POSITION_JITTER, 3)
            axis = rng.normal(size=3)
            angle = rng.uniform(-CAMERA_ROTATION_JITTER, CAMERA_ROTATION_JITTER)
            jitter = _axis_angle_quat(axis, angle)
            quat = np.zeros(4)
            mujoco.mju_mulQuat(quat, model.cam_quat[c], jitter)  # rotate in the camera frame
            rot = np.zeros(9)
            mujoco.mju_quat2Mat(rot, jitter)
            model.cam_quat[c] = quat
            model.cam_mat0[c] = (model.cam_mat0[c].reshape(3, 3) @ rot.reshape(3, 3)).ravel()
            model.cam_pos[c] += offset
            model.cam_pos0[c] += offset
            model.cam_fovy[c] += rng.uniform(-CAMERA_FOVY_JITTER, CAMERA_FOVY_JITTER)
            offsets.append(offset.tolist())
            angles.append(float(angle))
        return {"offsets": offsets, "angles": angles}

    def _draw_light(self, rng: np.random.Generator, changed: set[int]) -> dict[str, Any]:
        model = self.model
        for i in range(model.nlight):
            direction = _unit(model.light_dir[i]) + rng.uniform(
                -LIGHT_DIRECTION_JITTER, LIGHT_DIRECTION_JITTER, 3
            )
            direction[2] = min(direction[2], -LIGHT_MIN_DOWNWARD)
            model.light_dir[i] = model.light_dir0[i] = _unit(direction)
            tint = 1.0 + rng.uniform(-LIGHT_TINT, LIGHT_TINT, 3)
            model.light_diffuse[i] = np.clip(rng.uniform(*LIGHT_DIFFUSE_RANGE) * tint, 0, 1)
            model.light_ambient[i] = rng.uniform(*LIGHT_AMBIENT_RANGE)
        ambient = rng.uniform(*HEADLIGHT_AMBIENT_RANGE)
        diffuse = rng.uniform(*HEADLIGHT_DIFFUSE_RANGE)
        model.vis.headlight.ambient[:] = ambient
        model.vis.headlight.diffuse[:] = diffuse
        return {
            "directions": model.light_dir.tolist(),
            "diffuse": model.light_diffuse.tolist(),
            "headlight": [float(ambient), float(diffuse)],
        }
