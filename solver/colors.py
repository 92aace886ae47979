"""Per-vertex colors: validation, the sRGB transfer function, and colors from trimesh visuals.

A `Surface`'s colors are (N, 3) float64 in [0, 1], sRGB-encoded: the values PLY, OBJ and
XYZ files store and image textures hold. glTF's COLOR_0 is linear by its specification, so
glTF colors are converted on the way in (`linear_to_srgb`) and out (`srgb_to_linear`).

From a trimesh object only colors the data really has are taken: explicit vertex colors
(`visual.kind == 'vertex'`, not trimesh's default gray), a point cloud's colors, or a base
color texture sampled at the vertices' UV coordinates (bilinear, wrapping like glTF's default
sampler; textures over MAX_TEXTURE_PIXELS are not decoded). Face colors and untextured materials give no
per-vertex colors.
"""
from __future__ import annotations

import numpy as np

from .errors import InvalidGeometryError

MAX_TEXTURE_PIXELS = 8192 * 8192
"""Largest texture decoded for colors; a larger one leaves the geometry without colors (a 420 KB PNG of 12000 x
12000 pixels took 15 s and 1.3 GB to decode and sample)."""


def validate_colors(colors, count: int, *, name: str = "geometry") -> np.ndarray | None:
    """`colors` as an owned (count, 3) float64 array in [0, 1], or None.

    Accepts (count, 3) or (count, 4) (alpha is dropped); integer arrays are 0-255 values (uint8
    or any integer type) and are divided by 255; float arrays must already lie in [0, 1].
    Raises InvalidGeometryError on a wrong shape, NaN/inf, or values out of range.
    """
    if colors is None:
        return None
    try:
        array = np.asarray(colors)
    except (TypeError, ValueError) as exc:
        raise InvalidGeometryError(f"{name}: colors must be a numeric (N, 3) array") from exc
    if array.ndim != 2 or array.shape[1] not in (3, 4) or len(array) != count:
        raise InvalidGeometryError(f"{name}: colors must have shape ({count}, 3) (one RGB per vertex), "
                                   f"got {array.shape}")
    array = array[:, :3]
    if array.dtype == np.bool_ or not np.issubdtype(array.dtype, np.number):
        raise InvalidGeometryError(f"{name}: colors must be numbers, got dtype {array.dtype}")
    if np.issubdtype(array.dtype, np.integer):
        if len(array) and (array.min() < 0 or array.max() > 255):
            raise InvalidGeometryError(f"{name}: integer colors must lie in [0, 255], found "
                                       f"[{int(array.min())}, {int(array.max())}]")
        return array.astype(np.float64) / 255.0
    if np.iscomplexobj(array):
        raise InvalidGeometryError(f"{name}: colors must be real numbers")
    array = np.array(array, dtype=np.float64, copy=True)
    if not np.isfinite(array).all():
        bad = int((~np.isfinite(array)).any(axis=1).sum())
        raise InvalidGeometryError(f"{name}: {bad} colors are NaN or infinite")
    if len(array) and (array.min() < 0.0 or array.max() > 1.0):
        raise InvalidGeometryError(f"{name}: float colors must lie in [0, 1], found "
                                   f"[{array.min():.4g}, {array.max():.4g}] (pass 0-255 values as integers)")
    return array


def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    """The sRGB decoding function (IEC 61966-2-1), elementwise on values in [0, 1]."""
    c = np.asarray(c, dtype=np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(c: np.ndarray) -> np.ndarray:
    """The sRGB encoding function, the inverse of `srgb_to_linear`; clipped to [0, 1]."""
    c = np.clip(np.asarray(c, dtype=np.float64), 0.0, 1.0)
    return np.where(c <= 0.0031308, c * 12.92, 1.055 * c ** (1.0 / 2.4) - 0.055)


def sample_texture(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear lookup of an (H, W, C) uint8 image at (N, 2) UVs -> (N, C) float64 in [0, 1].

    UVs follow trimesh's convention (v = 0 at the bottom row); texel centres sit at
    ((i + 0.5) / W, (j + 0.5) / H) and coordinates wrap (glTF's default REPEAT sampler).
    Only the four texels around each vertex are read, so the image is never converted as a whole.
    """
    height, width = image.shape[:2]
    uv = np.asarray(uv, dtype=np.float64)
    x = np.mod(uv[:, 0], 1.0) * width - 0.5
    y = np.mod(1.0 - uv[:, 1], 1.0) * height - 0.5
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    x0 = x0.astype(np.int64)
    y0 = y0.astype(np.int64)
    xa, xb = np.mod(x0, width), np.mod(x0 + 1, width)
    ya, yb = np.mod(y0, height), np.mod(y0 + 1, height)

    def texel(rows, cols):
        return image[rows, cols].astype(np.float64)

    top = texel(ya, xa) * (1 - fx) + texel(ya, xb) * fx
    bottom = texel(yb, xa) * (1 - fx) + texel(yb, xb) * fx
    return np.clip((top * (1 - fy) + bottom * fy) / 255.0, 0.0, 1.0)


def trimesh_colors(geometry) -> np.ndarray | None:
    """The per-vertex colors a trimesh.Trimesh or PointCloud really carries, as (N, 3) or (N, 4) uint8 or
    (N, 3) float in [0, 1] (see `validate_colors`), or None."""
    import trimesh  # local: trimesh's visuals are only needed here

    count = len(geometry.vertices)
    if isinstance(geometry, trimesh.PointCloud):
        colors = geometry.colors
        return np.asarray(colors) if colors is not None and len(colors) == count and count else None
    visual = getattr(geometry, "visual", None)
    if visual is None:
        return None
    if visual.kind == "vertex":
        colors = visual.vertex_colors
        return np.asarray(colors) if len(colors) == count else None
    if visual.kind == "texture":
        return _texture_colors(visual, count)
    return None


def _texture_colors(visual, count: int) -> np.ndarray | None:
    """A TextureVisuals' base color texture at the vertices' UVs (times glTF's baseColorFactor and COLOR_0)."""
    uv = getattr(visual, "uv", None)
    material = getattr(visual, "material", None)
    if uv is None or material is None or len(uv) != count or count == 0:
        return None
    pbr = hasattr(material, "baseColorTexture")  # glTF's PBRMaterial; an OBJ's is a SimpleMaterial
    image = material.baseColorTexture if pbr else getattr(material, "image", None)
    if image is None or not hasattr(image, "size"):
        return None
    width, height = image.size  # known before decoding: trimesh opens images lazily
    if width * height > MAX_TEXTURE_PIXELS:
        return None
    try:
        pixels = np.asarray(image.convert("RGB") if image.mode != "RGB" else image, dtype=np.uint8)
        if _is_placeholder(image):
            return None
    except Exception:  # a texture that does not decode leaves the geometry without colors
        return None
    uv = np.asarray(uv, dtype=np.float64)[:, :2]
    if pixels.ndim != 3 or pixels.shape[2] != 3 or pixels.size == 0 or not np.isfinite(uv).all():
        return None
    colors = sample_texture(pixels, uv)
    factor = getattr(material, "baseColorFactor", None) if pbr else None
    vertex_color = getattr(visual, "vertex_attributes", {}).get("color") if pbr else None
    if factor is None and vertex_color is None:
        return colors
    # glTF: base color = baseColorFactor * texture * COLOR_0, in linear light
    linear = srgb_to_linear(colors)
    if factor is not None:
        linear = linear * unit_values(factor).reshape(-1)[:3]  # trimesh keeps the factor as uint8 RGBA
    if vertex_color is not None:
        extra = unit_values(vertex_color)
        if extra.ndim != 2 or len(extra) != count or extra.shape[1] < 3:
            return None
        linear = linear * extra[:, :3]
    return linear_to_srgb(linear)


def _is_placeholder(image) -> bool:
    """trimesh's stand-in when UVs come without a usable material: a 2x2 RGBA image of gray (100, 100, 100)."""
    if image.size != (2, 2) or image.mode != "RGBA":
        return False
    return bool(np.all(np.asarray(image) == np.array([100, 100, 100, 255], dtype=np.uint8)))


def unit_values(raw) -> np.ndarray:
    """Raw color data as float64 in [0, 1]: unsigned integers are normalized by their type's maximum (glTF's
    normalized UNSIGNED_BYTE / UNSIGNED_SHORT), floats are clipped, NaN becomes 0."""
    raw = np.asarray(raw)
    if np.issubdtype(raw.dtype, np.unsignedinteger):
        return raw.astype(np.float64) / float(np.iinfo(raw.dtype).max)
    values = np.nan_to_num(raw.astype(np.float64), nan=0.0, posinf=1.0, neginf=0.0)
    return np.clip(values, 0.0, 1.0)
