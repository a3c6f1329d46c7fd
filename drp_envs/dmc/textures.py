"""Procedural and user-supplied textures, and writing them into a compiled MuJoCo model.

Every procedural texture is drawn from a ``numpy.random.Generator`` so that an episode seed fixes
it. Patterns are generated at a modest resolution and resized to the texture's own size with
OpenCV, which keeps a reset cheap even for the 800 x 800 faces of dm_control's skybox.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import cv2
import mujoco
import numpy as np

from drp_envs.processes import claim_gl

PATTERN_SIZE = 128  # side (pixels) at which patterns are drawn before resizing to the texture
CHECKER_CELLS = (2, 16)  # checker cells per side, drawn uniformly in [low, high]
STRIPE_COUNT = (2, 20)  # stripes per side
NOISE_CELLS = (2, 12)  # lattice cells of the smooth value noise per side
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")

# mjtTexture values (mujoco 3.3): 2D textures, and cube/skybox maps stored as 6 stacked faces.
TEXTURE_2D = int(mujoco.mjtTexture.mjTEXTURE_2D)
CUBE_FACES = 6


def random_colour(rng: np.random.Generator) -> np.ndarray:
    """An RGB colour in [0, 1]^3, uniform over the cube."""
    return rng.uniform(0.0, 1.0, 3)


def _two_colours(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    return random_colour(rng), random_colour(rng)


def _to_uint8(img: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(img * 255.0), 0, 255).astype(np.uint8)


def checker(rng: np.random.Generator, size: int = PATTERN_SIZE) -> np.ndarray:
    """A checkerboard of two random colours: uint8 [size, size, 3]."""
    c1, c2 = _two_colours(rng)
    cells = int(rng.integers(CHECKER_CELLS[0], CHECKER_CELLS[1] + 1))
    idx = (np.arange(size) * cells) // size
    board = (idx[:, None] + idx[None, :]) % 2 == 0
    return _to_uint8(np.where(board[..., None], c1, c2))


def gradient(rng: np.random.Generator, size: int = PATTERN_SIZE) -> np.ndarray:
    """A linear gradient between two random colours along a random direction."""
    c1, c2 = _two_colours(rng)
    angle = rng.uniform(0.0, 2.0 * np.pi)
    y, x = np.mgrid[0:size, 0:size] / max(size - 1, 1)
    t = x * np.cos(angle) + y * np.sin(angle)
    t = (t - t.min()) / max(float(t.max() - t.min()), 1e-6)
    return _to_uint8(c1 + t[..., None] * (c2 - c1))


def stripes(rng: np.random.Generator, size: int = PATTERN_SIZE) -> np.ndarray:
    """Straight stripes of two random colours, horizontal or vertical."""
    c1, c2 = _two_colours(rng)
    count = int(rng.integers(STRIPE_COUNT[0], STRIPE_COUNT[1] + 1))
    band = ((np.arange(size) * count) // size) % 2 == 0
    mask = np.broadcast_to(band[:, None] if rng.random() < 0.5 else band[None, :], (size, size))
    return _to_uint8(np.where(mask[..., None], c1, c2))


def noise(rng: np.random.Generator, size: int = PATTERN_SIZE) -> np.ndarray:
    """Smooth value noise blending two random colours (a random lattice, bicubically resized)."""
    c1, c2 = _two_colours(rng)
    cells = int(rng.integers(NOISE_CELLS[0], NOISE_CELLS[1] + 1))
    lattice = rng.uniform(0.0, 1.0, (cells + 1, cells + 1)).astype(np.float32)
    t = np.clip(cv2.resize(lattice, (size, size), interpolation=cv2.INTER_CUBIC), 0.0, 1.0)
    return _to_uint8(c1 + t[..., None] * (c2 - c1))


PATTERNS: dict[str, Callable[[np.random.Generator, int], np.ndarray]] = {
    "checker": checker,
    "gradient": gradient,
    "stripes": stripes,
    "noise": noise,
}


class ImageFolder:
    """The user's own images (png/jpg), read once with OpenCV and handed out at random.

    Raises:
        ValueError: if ``folder`` is missing, not a folder, or holds no readable image.
    """

    def __init__(self, folder: str | Path) -> None:
        path = Path(folder)
        if not path.is_dir():
            raise ValueError(f"textures_dir {str(path)!r} is not an existing folder of images")
        files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        images, names = [], []
        for file in files:
            bgr = cv2.imread(str(file), cv2.IMREAD_COLOR)
            if bgr is not None:
                images.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
                names.append(file.name)
        if not images:
            raise ValueError(
                f"textures_dir {str(path)!r} holds no readable image; "
                f"expected files ending in {', '.join(IMAGE_SUFFIXES)}"
            )
        self.folder = path
        self.names = names
        self.images = images

    def __len__(self) -> int:
        return len(self.images)

    def draw(self, rng: np.random.Generator) -> tuple[int, np.ndarray]:
        """One image chosen uniformly: (index, uint8 [h, w, 3])."""
        i = int(rng.integers(len(self.images)))
        return i, self.images[i]


class TextureSource:
    """Draws texture images: procedural patterns, or the user's images when a folder is given."""

    def __init__(self, textures_dir: str | Path | None = None) -> None:
        self.images = None if textures_dir is None else ImageFolder(textures_dir)

    def draw(self, rng: np.random.Generator) -> tuple[str, np.ndarray]:
        """A (description, uint8 [h, w, 3] image) pair; the image is resized by the writer."""
        if self.images is not None:
            i, image = self.images.draw(rng)
            return f"image:{self.images.names[i]}", image
        kind = list(PATTERNS)[int(rng.integers(len(PATTERNS)))]
        return kind, PATTERNS[kind](rng, PATTERN_SIZE)


def texture_faces(model: mujoco.MjModel, tex_id: int) -> tuple[int, int, int]:
    """(faces, face height, width) of a texture: 1 face for 2D, 6 stacked faces for cube/skybox."""
    width, height = int(model.tex_width[tex_id]), int(model.tex_height[tex_id])
    if int(model.tex_type[tex_id]) == TEXTURE_2D:
        return 1, height, width
    return CUBE_FACES, height // CUBE_FACES, width


def texture_view(model: mujoco.MjModel, tex_id: int) -> np.ndarray:
    """A writable view of one texture's bytes: uint8 [height, width, nchannel]."""
    width, height = int(model.tex_width[tex_id]), int(model.tex_height[tex_id])
    nchannel = int(model.tex_nchannel[tex_id])
    start = int(model.tex_adr[tex_id])
    flat = model.tex_data[start : start + width * height * nchannel]
    return flat.reshape(height, width, nchannel)


def write_texture(model: mujoco.MjModel, tex_id: int, faces: list[np.ndarray]) -> None:
    """Write RGB images into a texture, resizing each to the face size.

    ``faces`` holds one image for a 2D texture, six for a cube or skybox (one image is repeated
    on every face if only one is given). A 4-channel texture gets an opaque alpha channel.
    """
    n_faces, face_h, width = texture_faces(model, tex_id)
    if len(faces) == 1:
        faces = faces * n_faces
    if len(faces) != n_faces:
        raise ValueError(f"texture {tex_id} has {n_faces} faces, got {len(faces)} images")
    view = texture_view(model, tex_id)
    for f, image in enumerate(faces):
        if image.shape[:2] != (face_h, width):
            image = cv2.resize(image, (width, face_h), interpolation=cv2.INTER_LINEAR)
        rows = slice(f * face_h, (f + 1) * face_h)
        view[rows, :, :3] = image[..., : min(3, view.shape[2])]
        if view.shape[2] == 4:
            view[rows, :, 3] = 255


def upload_textures(physics, tex_ids: list[int]) -> None:
    """Re-upload changed textures to the GPU (needed for tex_data edits to show)."""
    if not tex_ids:
        return
    model_ptr = physics.model.ptr
    claim_gl()
    with physics.contexts.gl.make_current() as ctx:
        context_ptr = physics.contexts.mujoco.ptr
        for tex_id in tex_ids:
            ctx.call(mujoco.mjr_uploadTexture, model_ptr, context_ptr, int(tex_id))
