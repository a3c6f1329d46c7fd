"""Exact motion from the simulator's own state: optical flow and point tracks with no estimator.

Each pixel of a rendered frame shows a surface point of some body (or the sky, at infinity).
The renderer gives, per pixel, the body it shows and its depth along the camera's view axis;
unprojecting the pixel with that moment's camera pose gives the point in the world, and
expressing it in its body's frame fixes it to the body. After the simulator steps, the point is
moved with its body's new pose and projected with the new camera pose: the difference of the two
image positions is the exact flow of that pixel. A point behind another body after the step
still gets its position (where the surface point went), as optical flow defines it.

Conventions match :mod:`drp_envs.atomic`: positions are (x, y) in pixel-index units, pixel
centres at integers (the centre of the top-left pixel is (0, 0)); flow is (dx, dy) of the frame
``t -> t+1`` at each pixel of frame ``t``. Cameras look along their -z axis with +y up, a
vertical field of view ``fovy`` and square frames.

Nothing here estimates anything: it is the reference the extractor is measured against
(``benchmarks/atomic_accuracy.py``) and the source of the ``atomic_source="simulator"``
environment mode.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass(frozen=True)
class CameraView:
    """A pinhole camera at one moment.

    Attributes:
        position: float64 [3], the camera's origin in the world.
        rotation: float64 [3, 3], its axes in the world as columns (x right, y up, z back).
        fovy: vertical field of view in degrees.
        size: side of the square frame in pixels.
        flip_rows: frames are stored bottom row first (as Meta-World's upside-down corner
            cameras are returned upright).
    """

    position: np.ndarray
    rotation: np.ndarray
    fovy: float
    size: int
    flip_rows: bool = False

    @property
    def focal(self) -> float:
        """Focal length in pixels."""
        return 0.5 * self.size / np.tan(np.deg2rad(self.fovy) / 2.0)

    def _to_image(self, cx: np.ndarray, cy: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Image positions of camera-frame coordinates (x, y) at ``depth`` along -z."""
        half, f = 0.5 * self.size, self.focal
        with np.errstate(divide="ignore", invalid="ignore"):
            x = half + f * cx / depth - 0.5
            y = half - f * cy / depth - 0.5
        if self.flip_rows:
            y = self.size - 1 - y
        return np.stack([x, y], axis=-1)

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Image positions [N, 2] and view-axis depths [N] of world points [N, 3]."""
        local = (np.asarray(points, np.float64) - self.position) @ self.rotation
        depth = -local[:, 2]
        return self._to_image(local[:, 0], local[:, 1], depth), depth

    def project_directions(self, directions: np.ndarray) -> np.ndarray:
        """Image positions [N, 2] of points at infinity along world ``directions`` [N, 3]."""
        local = np.asarray(directions, np.float64) @ self.rotation
        return self._to_image(local[:, 0], local[:, 1], -local[:, 2])

    def rays(self, xy: np.ndarray) -> np.ndarray:
        """World directions [N, 3] through image positions ``xy`` [N, 2], scaled to unit depth."""
        xy = np.asarray(xy, np.float64)
        half, f = 0.5 * self.size, self.focal
        y = self.size - 1 - xy[:, 1] if self.flip_rows else xy[:, 1]
        local = np.stack(
            [(xy[:, 0] + 0.5 - half) / f, -(y + 0.5 - half) / f, -np.ones(len(xy))], axis=-1
        )
        return local @ self.rotation.T


@dataclass(frozen=True)
class SceneGeometry:
    """What one rendered frame shows at each pixel, for ground truth.

    Attributes:
        geom_ids: int32 [S, S], the MuJoCo geom drawn at each pixel (-1: none, e.g. sky or a site).
        body_ids: int32 [S, S], the body that surface belongs to (-1: sky or unknown).
        depth: float32 [S, S], distance along the view axis in metres (inf where ``body_ids``
            is -1).
        camera: the camera the frame was rendered from.
    """

    geom_ids: np.ndarray
    body_ids: np.ndarray
    depth: np.ndarray
    camera: CameraView


@dataclass(frozen=True)
class BodyPoses:
    """World poses of every body at one moment: ``positions`` [B, 3], ``rotations`` [B, 3, 3]."""

    positions: np.ndarray
    rotations: np.ndarray

    @classmethod
    def of(cls, data) -> BodyPoses:
        """A copy of the poses in MuJoCo ``data`` (``xpos``, ``xmat``)."""
        rotations = np.array(data.xmat, np.float64).reshape(-1, 3, 3)
        return cls(np.array(data.xpos, np.float64), rotations)


class GroundTruthSource(Protocol):
    """A simulator backend that can say what it renders (both DRP backends are)."""

    def scene_geometry(self) -> SceneGeometry:
        """The geometry of the current state as the frame shows it (a segmentation pass)."""

    def body_poses(self) -> BodyPoses:
        """The bodies' poses in the current state."""

    def camera_view(self) -> CameraView:
        """The camera the frames come from, in the current state."""


@dataclass(frozen=True)
class SurfacePoints:
    """Points fixed to bodies (or, with ``body`` -1, directions fixed in the world).

    Attributes:
        body: int [N], the body each point is fixed to, -1 for a point at infinity (sky).
        local: float64 [N, 3], the point in its body's frame (for -1: a world direction).
    """

    body: np.ndarray
    local: np.ndarray

    @classmethod
    def attach(cls, geometry: SceneGeometry, poses: BodyPoses, xy: np.ndarray) -> SurfacePoints:
        """The surface points seen at image positions ``xy`` [N, 2] (sub-pixel allowed).

        Each takes the body and depth of its nearest pixel and lies on the exact ray through
        ``xy``.
        """
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        s = geometry.camera.size
        ix = np.clip(np.rint(xy).astype(np.intp), 0, s - 1)
        body = geometry.body_ids[ix[:, 1], ix[:, 0]].astype(np.intp)
        depth = geometry.depth[ix[:, 1], ix[:, 0]].astype(np.float64)
        rays = geometry.camera.rays(xy)
        sky = body < 0
        world = geometry.camera.position + rays * np.where(sky, 1.0, depth)[:, None]
        local = np.where(sky[:, None], rays, 0.0)
        solid = ~sky
        if solid.any():
            b = body[solid]
            offset = world[solid] - poses.positions[b]
            local[solid] = np.einsum("nij,ni->nj", poses.rotations[b], offset)
        return cls(body, local)

    def __len__(self) -> int:
        return len(self.body)

    def positions(self, poses: BodyPoses, camera: CameraView) -> tuple[np.ndarray, np.ndarray]:
        """Image positions [N, 2] of the points under ``poses`` seen by ``camera``, and whether
        each lies in front of the camera (bool [N])."""
        xy = np.empty((len(self), 2))
        front = np.ones(len(self), bool)
        sky = self.body < 0
        if sky.any():
            xy[sky] = camera.project_directions(self.local[sky])
            front[sky] = (self.local[sky] @ camera.rotation)[:, 2] < 0
        solid = ~sky
        if solid.any():
            b = self.body[solid]
            turned = np.einsum("nij,nj->ni", poses.rotations[b], self.local[solid])
            world = poses.positions[b] + turned
            xy[solid], depth = camera.project(world)
            front[solid] = depth > 0
        return xy, front


def pixel_centres(size: int) -> np.ndarray:
    """(x, y) of every pixel [size * size, 2], row by row."""
    ys, xs = np.mgrid[0:size, 0:size]
    return np.stack([xs.ravel(), ys.ravel()], axis=-1).astype(np.float64)


def exact_flow(
    geometry: SceneGeometry, poses: BodyPoses, next_poses: BodyPoses, next_camera: CameraView
) -> np.ndarray:
    """Flow float32 [S, S, 2] of the frame ``geometry`` shows to the state of ``next_poses``.

    Pixels whose point ends behind the camera get zero flow.
    """
    s = geometry.camera.size
    grid = pixel_centres(s)
    points = SurfacePoints.attach(geometry, poses, grid)
    moved, front = points.positions(next_poses, next_camera)
    flow = np.where(front[:, None], moved - grid, 0.0)
    return flow.reshape(s, s, 2).astype(np.float32)


class SimulatorMotion:
    """Exact flow of consecutive frames of a :class:`GroundTruthSource`, one step at a time.

    Call :meth:`capture` after each render (reset and step) and :meth:`flow` after the next
    one: it returns the flow from the captured frame to the current state.
    """

    def __init__(self, source: GroundTruthSource) -> None:
        self.source = source
        self.geometry: SceneGeometry | None = None
        self.poses: BodyPoses | None = None

    def capture(self) -> None:
        """Remember the geometry and poses of the current frame."""
        self.geometry = self.source.scene_geometry()
        self.poses = self.source.body_poses()

    def flow(self) -> np.ndarray:
        """Exact flow from the captured frame to the current state; then captures the current."""
        if self.geometry is None or self.poses is None:
            raise RuntimeError("SimulatorMotion.capture() must precede flow()")
        next_poses = self.source.body_poses()
        flow = exact_flow(self.geometry, self.poses, next_poses, self.source.camera_view())
        self.capture()
        return flow
