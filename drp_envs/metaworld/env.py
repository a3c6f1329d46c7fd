"""The DRP environment over a Meta-World v3 task: pixels + atomic-action tokens."""

from __future__ import annotations

from drp_envs.base import DRPEnv, check_render_mode
from drp_envs.metaworld.backend import MetaWorldBackend


class MetaWorldEnv(DRPEnv):
    """A Meta-World v3 task as a DRP environment (supplementary 10.2.2).

    Observations follow :mod:`drp_envs.base` (``pixels`` uint8 [S, S, 3] from the "corner" camera,
    ``atomic_flow`` [K, P, P, 2], ``atomic_coords`` [K, 2], ``atomic_mask`` [K]); the keypoints
    are sampled on the robot and the moving objects (the renderer's foreground). Actions are
    4-dim in [-1, 1] (hand xyz displacement, gripper effort); out-of-bound actions are clipped to
    [-1, 1], as Meta-World does, and a wrong shape or a NaN/inf raises ``ValueError``. Episodes
    last 500 steps with no action repeat; success (``info["success"]``, 0.0 / 1.0) does not end
    them. Rewards are Meta-World's (0 to 10). ``info["state"]`` carries the raw 39-dim state for
    scripted policies; it is not part of the observation.

    ``reset(seed=s)`` reproduces the episode exactly: goal and object positions, frames and
    keypoints.

    The six tasks of the paper are registered (``DRP/DrawerOpen-v0``, ...). Any other v3 task::

        env = gymnasium.make("DRP/MetaWorld-v0", task="pick-place-v3")

    Args:
        task: a Meta-World v3 task name (:func:`~drp_envs.metaworld.metaworld_task_names`).
        num_points: K, atomic actions per frame.
        patch_size: P, side of each flow patch.
        image_size: side of the square frames.
        render_mode: ``None`` or ``"rgb_array"``.
        camera: Meta-World camera name.
        atomic_mode: ``"local"`` (K flow patches) or ``"global"`` (one token: the whole flow
            field, the paper's Global Flow ablation).
        atomic_source: ``"estimated"`` (default) or ``"simulator"`` (tokens from the
            simulator's exact flow: an upper-bound ablation, see :mod:`drp_envs.base`).
    """

    def __init__(
        self,
        task: str = "reach-v3",
        num_points: int = 16,
        patch_size: int = 16,
        image_size: int = 64,
        render_mode: str | None = None,
        camera: str = "corner",
        atomic_mode: str = "local",
        atomic_source: str = "estimated",
    ) -> None:
        check_render_mode(render_mode)  # before building anything
        kwargs = {k: v for k, v in locals().items() if k not in ("self", "__class__")}
        backend = MetaWorldBackend(task, image_size=image_size, camera=camera)
        try:
            super().__init__(
                backend,
                num_points,
                patch_size,
                image_size,
                render_mode,
                atomic_mode=atomic_mode,
                atomic_source=atomic_source,
            )
        except Exception:
            backend.close()
            raise
        self.task = task
        self._init_kwargs = kwargs
