"""The render camera: UsdGeom.Camera plus UsdRender settings, as numpy rays.

Conventions follow UsdGeomCamera: the camera looks down its local -Z with +Y
up; focal length, apertures and aperture offsets are in tenths of a scene
unit (Gf.Camera's APERTURE_UNIT and FOCAL_LENGTH_UNIT are 0.1), which only
matters for orthographic cameras, whose film back is the screen window itself.
Pixels are counted from the top-left of the image; pixel (i, j) covers
[i, i+1) × [j, j+1) and its centre is (i + 0.5, j + 0.5).

When the image aspect ratio (width · pixelAspectRatio / height) differs from
the aperture's, the aperture is conformed as UsdRenderSettings'
``aspectRatioConformPolicy`` says; its default, ``expandAperture``, grows the
aperture in one direction so that it holds the authored one.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import InputError, NotFoundError, StageError

#: Gf.Camera: apertures and focal length are in tenths of a scene unit.
APERTURE_UNIT = 0.1

CONFORM_POLICIES = ("expandAperture", "cropAperture", "adjustApertureWidth",
                    "adjustApertureHeight", "adjustPixelAspectRatio")


def parse_resolution(text: str | tuple[int, int] | list[int]) -> tuple[int, int]:
    """``"1920x1080"`` (or a pair) -> (1920, 1080); a clear error otherwise (limits: pointsss.limits)."""
    from ..limits import parse_resolution as parse

    return parse(text)


def parse_tiles(text: str | tuple[int, int] | list[int]) -> tuple[int, int]:
    """``"4x2"`` -> (4 columns, 2 rows); a clear error otherwise (limits: pointsss.limits)."""
    from ..limits import parse_tiles as parse

    return parse(text)


def tile_window(index: int, tiles: tuple[int, int], resolution: tuple[int, int]) -> tuple[int, int, int, int]:
    """Pixel window (x0, y0, x1, y1), end exclusive, of tile ``index``.

    Tiles are numbered row-major from the top-left: index = row · C + column.
    Tile edges are at round(k · W / C), so tiles differ by at most one pixel.
    """
    cols, rows = parse_tiles(tiles)
    width, height = parse_resolution(resolution)
    n = cols * rows
    if not isinstance(index, (int, np.integer)) or isinstance(index, bool):
        raise InputError(f"tile index {index!r} is not an integer")
    if index < 0 or index >= n:
        raise InputError(f"tile index {index} is out of range: a {cols}x{rows} tiling has tiles 0 to {n - 1}")
    if cols > width or rows > height:
        raise InputError(f"a {cols}x{rows} tiling does not fit a {width}x{height} image: use fewer tiles")
    col, row = int(index) % cols, int(index) // cols
    x0 = (col * width) // cols
    x1 = ((col + 1) * width) // cols
    y0 = (row * height) // rows
    y1 = ((row + 1) * height) // rows
    return x0, y0, x1, y1


def _mix64(x: np.ndarray) -> np.ndarray:
    """splitmix64 finaliser: a counter-based hash, so a pixel's samples depend
    only on the pixel and sample index, never on the tile that draws them."""
    x = x.astype(np.uint64, copy=True)
    with np.errstate(over="ignore"):
        x ^= x >> np.uint64(30)
        x *= np.uint64(0xBF58476D1CE4E5B9)
        x ^= x >> np.uint64(27)
        x *= np.uint64(0x94D049BB133111EB)
        x ^= x >> np.uint64(31)
    return x


def _uniform(key: np.ndarray, stream: int) -> np.ndarray:
    with np.errstate(over="ignore"):
        k = key.astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15) + np.uint64(stream * 0xD1B54A32D192ED03 & (2**64 - 1))
    return (_mix64(k) >> np.uint64(11)).astype(np.float64) * (1.0 / 9007199254740992.0)


def pixel_samples(pixel_ids: np.ndarray, spp: int) -> np.ndarray:
    """Sub-pixel offsets in [0,1)² for each pixel: (P, spp, 2).

    spp = 1 samples the pixel centre. A square spp is a jittered n×n grid;
    any other spp is N-rooks (Latin hypercube): one sample per row and per
    column stratum, columns permuted per pixel.
    """
    spp = int(spp)
    pix = np.asarray(pixel_ids, dtype=np.uint64)
    if spp == 1:
        return np.full((len(pix), 1, 2), 0.5)
    s = np.arange(spp, dtype=np.uint64)
    key = pix[:, None] * np.uint64(spp) + s[None, :]
    jx, jy = _uniform(key, 1), _uniform(key, 2)
    n = int(round(np.sqrt(spp)))
    if n * n == spp:
        ix = (s % np.uint64(n)).astype(np.float64)
        iy = (s // np.uint64(n)).astype(np.float64)
        return np.stack([(ix + jx) / n, (iy + jy) / n], axis=-1)
    perm = np.argsort(_uniform(key, 3), axis=1).astype(np.float64)
    iy = np.broadcast_to(s.astype(np.float64), perm.shape)
    return np.stack([(perm + jx) / spp, (iy + jy) / spp], axis=-1)


@dataclass
class Camera:
    """A pinhole (perspective) or orthographic camera with an image size.

    to_world: (4,4) float64 camera-to-world matrix in USD's row-vector form
        (p_world = [p, 1] @ to_world).
    focal_length, aperture (h, v), offset (h, v): tenths of a scene unit, the
        aperture already conformed to the image aspect.
    clipping: (near, far) in scene units along the view axis.
    """

    to_world: np.ndarray
    resolution: tuple[int, int]
    focal_length: float = 50.0
    aperture: tuple[float, float] = (36.0, 24.0)
    offset: tuple[float, float] = (0.0, 0.0)
    clipping: tuple[float, float] = (0.1, 1.0e6)
    projection: str = "perspective"
    pixel_aspect: float = 1.0
    path: str = ""
    info: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.to_world = np.asarray(self.to_world, dtype=np.float64).reshape(4, 4)
        self.resolution = parse_resolution(self.resolution)
        if self.projection not in ("perspective", "orthographic"):
            raise InputError(f"camera {self.path or ''} projection {self.projection!r} is not perspective or orthographic")
        if self.projection == "perspective" and not self.focal_length > 0:
            raise InputError(f"camera {self.path} focalLength {self.focal_length} must be positive")
        if not (self.aperture[0] > 0 and self.aperture[1] > 0):
            raise InputError(f"camera {self.path} apertures {self.aperture} must be positive")
        self.to_camera = np.linalg.inv(self.to_world)

    # -- the screen window -----------------------------------------------------

    def _window(self) -> tuple[float, float, float, float]:
        """(left, right, bottom, top) of the film window, in the units of the
        projection plane: at focal distance for perspective (tenths), scene
        units for orthographic."""
        (ha, va), (ho, vo) = self.aperture, self.offset
        scale = APERTURE_UNIT if self.projection == "orthographic" else 1.0
        return ((ho - 0.5 * ha) * scale, (ho + 0.5 * ha) * scale,
                (vo - 0.5 * va) * scale, (vo + 0.5 * va) * scale)

    def _film_from_raster(self, px: np.ndarray, py: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        left, right, bottom, top = self._window()
        w, h = self.resolution
        return left + (right - left) * (px / w), top - (top - bottom) * (py / h)

    @property
    def position(self) -> np.ndarray:
        return self.to_world[3, :3].copy()

    # -- rays ------------------------------------------------------------------

    def rays_through(self, px: np.ndarray, py: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World-space ray origins (on the near plane) and unit directions
        through raster positions (px, py)."""
        fx, fy = self._film_from_raster(np.asarray(px, np.float64), np.asarray(py, np.float64))
        near = float(self.clipping[0])
        if self.projection == "perspective":
            d_cam = np.stack([fx, fy, np.full_like(fx, -float(self.focal_length))], axis=-1)
            o_cam = d_cam * (near / float(self.focal_length))
        else:
            o_cam = np.stack([fx, fy, np.full_like(fx, -near)], axis=-1)
            d_cam = np.broadcast_to(np.array([0.0, 0.0, -1.0]), o_cam.shape)
        rot, trans = self.to_world[:3, :3], self.to_world[3, :3]
        origins = o_cam @ rot + trans
        dirs = d_cam @ rot
        dirs = dirs / np.linalg.norm(dirs, axis=-1, keepdims=True)
        return origins, dirs

    @property
    def view_axis(self) -> np.ndarray:
        """Unit world direction the camera looks along (its local -Z)."""
        d = np.array([0.0, 0.0, -1.0]) @ self.to_world[:3, :3]
        return d / np.linalg.norm(d)

    def ray_tfar(self, dirs: np.ndarray) -> np.ndarray:
        """Distance from a ray's near-plane origin to the far clipping plane."""
        near, far = self.clipping
        cos = np.clip(np.asarray(dirs, np.float64) @ self.view_axis, 1e-12, None)
        return (float(far) - float(near)) / cos

    def generate_rays(self, window: tuple[int, int, int, int] | None = None, spp: int = 1):
        """Camera rays for the pixels of ``window`` (x0, y0, x1, y1, end exclusive).

        Returns (origins (R,3) f64, dirs (R,3) f64 unit, pixel (R,) int64 —
        the row-major index within the window, weights (R,) f64 — the box
        filter, 1/spp each). A pixel gets the same samples whatever window
        it is drawn in.
        """
        spp = int(spp)
        if spp < 1:
            raise InputError(f"spp {spp} must be at least 1")
        w, h = self.resolution
        x0, y0, x1, y1 = window if window is not None else (0, 0, w, h)
        if not (0 <= x0 < x1 <= w and 0 <= y0 < y1 <= h):
            raise InputError(f"pixel window {(x0, y0, x1, y1)} is empty or outside the {w}x{h} image")
        xs, ys = np.meshgrid(np.arange(x0, x1), np.arange(y0, y1), indexing="xy")
        xs, ys = xs.ravel(), ys.ravel()
        global_id = ys.astype(np.int64) * w + xs
        offs = pixel_samples(global_id, spp)  # (P, spp, 2)
        px = (xs[:, None] + offs[..., 0]).ravel()
        py = (ys[:, None] + offs[..., 1]).ravel()
        origins, dirs = self.rays_through(px, py)
        pixel = np.repeat(np.arange(len(xs), dtype=np.int64), spp)
        weights = np.full(len(pixel), 1.0 / spp)
        return origins, dirs, pixel, weights

    # -- projection --------------------------------------------------------------

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Raster coordinates (M,2) (x right, y down, pixels) and depth (M,)
        (distance along the view axis, positive in front) of world points.
        Points behind a perspective camera get NaN raster coordinates."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        pc = p @ self.to_camera[:3, :3] + self.to_camera[3, :3]
        depth = -pc[:, 2]
        left, right, bottom, top = self._window()
        if self.projection == "perspective":
            with np.errstate(divide="ignore", invalid="ignore"):
                s = np.where(depth > 0, float(self.focal_length) / depth, np.nan)
            fx, fy = pc[:, 0] * s, pc[:, 1] * s
        else:
            fx, fy = pc[:, 0], pc[:, 1]
        w, h = self.resolution
        px = (fx - left) / (right - left) * w
        py = (top - fy) / (top - bottom) * h
        return np.stack([px, py], axis=-1), depth

    def in_frustum(self, points: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Which world points lie within the view frustum grown by ``margin``
        scene units on every side (near and far planes included)."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        pc = p @ self.to_camera[:3, :3] + self.to_camera[3, :3]
        depth = -pc[:, 2]
        near, far = self.clipping
        m = float(margin)
        ok = (depth >= near - m) & (depth <= far + m)
        left, right, bottom, top = self._window()
        if self.projection == "orthographic":
            return ok & (pc[:, 0] >= left - m) & (pc[:, 0] <= right + m) & (pc[:, 1] >= bottom - m) & (pc[:, 1] <= top + m)
        f = float(self.focal_length)
        # Each side plane passes through the eye; distance of a point to the
        # plane, against the margin.
        for a, sign in ((left, -1.0), (right, 1.0)):
            n = np.array([sign * f, 0.0, sign * a])  # outward normal of the plane x·f = a·(-z)
            n /= np.linalg.norm(n)
            ok &= pc @ n <= m
        for b, sign in ((bottom, -1.0), (top, 1.0)):
            n = np.array([0.0, sign * f, sign * b])
            n /= np.linalg.norm(n)
            ok &= pc @ n <= m
        return ok

    def ndc_projection(self) -> np.ndarray:
        """Camera space -> OpenEXR NDC, row vectors (4x4 float64): x right, y down, (0, 0) and (1, 1) the
        top-left and bottom-right image corners after the divide by the fourth coordinate (the depth, for a
        perspective camera; 1 for an orthographic one). ``world_to_camera @ ndc_projection()`` is worldToNDC."""
        left, right, bottom, top = self._window()
        sx, sy = 1.0 / (right - left), 1.0 / (top - bottom)
        m = np.zeros((4, 4))
        if self.projection == "perspective":
            f = float(self.focal_length)
            # x' = f·x·sx + left·sx·z, y' = -f·y·sy - top·sy·z, z' = 1, w' = -z (the depth)
            m[0, 0], m[2, 0] = f * sx, left * sx
            m[1, 1], m[2, 1] = -f * sy, -top * sy
            m[3, 2] = 1.0
            m[2, 3] = -1.0
        else:
            m[0, 0], m[3, 0] = sx, -left * sx
            m[1, 1], m[3, 1] = -sy, top * sy
            m[2, 2] = -1.0
            m[3, 3] = 1.0
        return m

    def to_dict(self) -> dict[str, Any]:
        return {"path": self.path, "resolution": list(self.resolution), "projection": self.projection,
                "focal_length": self.focal_length, "aperture": list(self.aperture),
                "offset": list(self.offset), "clipping": list(self.clipping),
                "pixel_aspect": self.pixel_aspect, "to_world": self.to_world.tolist()}


def conform_aperture(aperture: tuple[float, float], resolution: tuple[int, int], pixel_aspect: float = 1.0,
                     policy: str = "expandAperture") -> tuple[tuple[float, float], float]:
    """Apertures (h, v) matched to the image aspect; returns (aperture, pixel_aspect)."""
    ha, va = float(aperture[0]), float(aperture[1])
    w, h = resolution
    image_aspect = w * pixel_aspect / h
    ap_aspect = ha / va
    if policy not in CONFORM_POLICIES:
        raise InputError(f"aspectRatioConformPolicy {policy!r} is not one of {', '.join(CONFORM_POLICIES)}")
    if policy == "adjustPixelAspectRatio":
        return (ha, va), ap_aspect * h / w
    if np.isclose(image_aspect, ap_aspect, rtol=1e-9):
        return (ha, va), pixel_aspect
    wider = image_aspect > ap_aspect
    if policy == "adjustApertureWidth" or (policy == "expandAperture" and wider) or (policy == "cropAperture" and not wider):
        return (va * image_aspect, va), pixel_aspect
    return (ha, ha / image_aspect), pixel_aspect


def check_lens(path: str, time: float, projection: str, gf) -> None:
    """A StageError naming the camera when an aperture or (perspective) the focal
    length is not a positive finite number, or the clipping range is not finite
    and increasing: such a camera has no image, and conforming the aperture to
    the resolution would otherwise paper over a zero one."""
    where = f"camera {path} at time {time:g}"
    values = [("horizontalAperture", gf.horizontalAperture), ("verticalAperture", gf.verticalAperture)]
    if projection == "perspective":
        values.append(("focalLength", gf.focalLength))
    for name, v in values:
        v = float(v)
        if not (np.isfinite(v) and v > 0):
            raise StageError(f"{where}: {name} = {v:g} must be a positive number (tenths of a scene unit)")
    for name, v in (("horizontalApertureOffset", gf.horizontalApertureOffset),
                    ("verticalApertureOffset", gf.verticalApertureOffset)):
        if not np.isfinite(float(v)):
            raise StageError(f"{where}: {name} = {float(v):g} is not finite")
    near, far = float(gf.clippingRange.min), float(gf.clippingRange.max)
    if not (np.isfinite(near) and np.isfinite(far) and near < far):
        raise StageError(f"{where}: clippingRange ({near:g}, {far:g}) must be two finite numbers, near < far")
    m = np.array(gf.transform, dtype=np.float64)
    if not np.isfinite(m).all() or abs(float(np.linalg.det(m[:3, :3]))) == 0.0:
        raise StageError(f"{where}: its transform is not finite or not invertible")


def _render_settings(stage):
    from pxr import Sdf, UsdRender

    path = stage.GetMetadata("renderSettingsPrimPath") if stage.HasAuthoredMetadata("renderSettingsPrimPath") else ""
    if not path:
        return None
    prim = stage.GetPrimAtPath(Sdf.Path(path))
    if not prim or not prim.IsA(UsdRender.Settings):
        raise StageError(f"stage metadata renderSettingsPrimPath names {path}, which is not a RenderSettings prim")
    return UsdRender.Settings(prim)


#: The image width a lone camera gets when nothing gives a resolution (husk-like); the height follows the aperture.
DEFAULT_WIDTH = 1920


def stage_cameras(stage) -> list[str]:
    """The paths of every UsdGeom.Camera on the stage, in traversal order."""
    from pxr import Usd, UsdGeom

    return [str(p.GetPath()) for p in Usd.PrimRange.Stage(stage, Usd.TraverseInstanceProxies(Usd.PrimDefaultPredicate))
            if p.IsA(UsdGeom.Camera)]


def default_resolution(aperture: tuple[float, float]) -> tuple[int, int]:
    """DEFAULT_WIDTH wide, as tall as the aperture's aspect makes it (36 x 24 mm: 1920x1280,
    a 16:9 aperture: 1920x1080), at least one pixel."""
    ha, va = float(aperture[0]), float(aperture[1])
    return DEFAULT_WIDTH, max(1, int(round(DEFAULT_WIDTH * va / ha)))


_NOTICES: set[str] = set()


def _notice(message: str) -> None:
    """A notice on stderr, once per process (a render's tasks resolve the camera many times)."""
    import sys

    if message not in _NOTICES:
        _NOTICES.add(message)
        print(f"pointsss: notice: {message}", file=sys.stderr)


def notices_said() -> tuple[str, ...]:
    """The notices this process has printed (a render hands them to its workers)."""
    return tuple(sorted(_NOTICES))


def notices_already_said(messages: Any) -> None:
    """Notices another process of the same command printed: not printed again here."""
    _NOTICES.update(str(m) for m in messages)


def _lone_camera(stage, time: float, res: tuple[int, int] | None) -> tuple[str, tuple[int, int]]:
    """With no render settings and no camera named: the stage's only camera and, when no resolution
    is given, DEFAULT_WIDTH scaled to its aperture, said in a notice on stderr. No camera, or two
    cameras or more, stay an error (naming them)."""
    from pxr import Sdf, Usd, UsdGeom

    cameras = stage_cameras(stage)
    if not cameras:
        raise InputError("no camera: the stage has no UsdRender settings naming one and no UsdGeom.Camera; "
                         "pass --camera /path/to/Camera")
    if len(cameras) > 1:
        shown = ", ".join(cameras[:8]) + (f" and {len(cameras) - 8} more" if len(cameras) > 8 else "")
        raise InputError(f"no camera: the stage has no UsdRender settings naming one and {len(cameras)} "
                         f"cameras ({shown}); pass --camera with one of them")
    path = cameras[0]
    name = stage.GetRootLayer().identifier
    if res is None:
        gf = UsdGeom.Camera(stage.GetPrimAtPath(Sdf.Path(path))).GetCamera(Usd.TimeCode(time))
        check_lens(path, time, "orthographic", gf)  # the apertures the default resolution follows
        res = default_resolution((gf.horizontalAperture, gf.verticalAperture))
        _notice(f"stage {name} has no render settings: rendering its only camera {path} at {res[0]}x{res[1]} "
                f"({DEFAULT_WIDTH} wide, the aperture's aspect; pass --resolution to choose)")
    else:
        _notice(f"stage {name} has no render settings: rendering its only camera {path} (pass --camera to choose)")
    return path, res


def resolve_camera(stage, time: float, camera_path: str | None = None,
                   resolution: str | tuple[int, int] | None = None) -> Camera:
    """The render camera of ``stage`` at ``time``.

    ``camera_path`` / ``resolution`` override what the stage's UsdRender
    settings (stage metadata ``renderSettingsPrimPath``) say; one of the two
    sources must give each. A stage with no render settings and exactly one
    camera renders that camera, at DEFAULT_WIDTH wide scaled to its aperture
    when no resolution is given, with a notice on stderr.
    """
    from pxr import Gf, Sdf, Tf, Usd, UsdGeom

    settings = _render_settings(stage)
    pixel_aspect, policy = 1.0, "expandAperture"
    res = parse_resolution(resolution) if resolution is not None else None
    cam_path = camera_path
    if settings is not None:
        if cam_path is None:
            targets = settings.GetCameraRel().GetForwardedTargets()
            if targets:
                cam_path = str(targets[0])
        if res is None:
            attr = settings.GetResolutionAttr()
            if attr.HasAuthoredValue():
                res = parse_resolution(tuple(attr.Get()))
        a = settings.GetPixelAspectRatioAttr()
        if a.HasAuthoredValue():
            pixel_aspect = float(a.Get())
        a = settings.GetAspectRatioConformPolicyAttr()
        if a.HasAuthoredValue():
            policy = str(a.Get())
    if settings is None and cam_path is None:
        cam_path, res = _lone_camera(stage, time, res)
    if cam_path is None:
        raise InputError("no camera: the stage has no UsdRender settings naming one; pass --camera /path/to/Camera")
    if res is None:
        raise InputError("no resolution: the stage's render settings give none; pass --resolution WIDTHxHEIGHT")
    try:
        sdf_path = Sdf.Path(cam_path)
    except Exception:  # noqa: BLE001 - pxr raises Tf errors of its own types
        sdf_path = Sdf.Path()
    prim = stage.GetPrimAtPath(sdf_path) if sdf_path.IsAbsolutePath() else None
    if not prim:
        raise NotFoundError(f"camera {cam_path} does not exist on the stage: check --camera or the render settings")
    if not prim.IsA(UsdGeom.Camera):
        raise StageError(f"{cam_path} is a {prim.GetTypeName() or 'typeless prim'}, not a UsdGeom.Camera")
    try:
        gf = UsdGeom.Camera(prim).GetCamera(Usd.TimeCode(time))
    except Tf.ErrorException as e:  # a value USD cannot unpack: a damaged layer
        raise StageError(f"camera {prim.GetPath()} cannot be read from {stage.GetRootLayer().identifier}: "
                         f"{' '.join(str(e).split())[-300:]}: is the layer damaged? fix or re-export it") from None
    projection = "orthographic" if gf.projection == Gf.Camera.Orthographic else "perspective"
    check_lens(str(prim.GetPath()), time, projection, gf)
    aperture, pixel_aspect = conform_aperture((gf.horizontalAperture, gf.verticalAperture), res, pixel_aspect, policy)
    clip = gf.clippingRange
    m = np.array(gf.transform, dtype=np.float64).reshape(4, 4)
    return Camera(to_world=m, resolution=res, focal_length=float(gf.focalLength), aperture=aperture,
                  offset=(float(gf.horizontalApertureOffset), float(gf.verticalApertureOffset)),
                  clipping=(float(clip.min), float(clip.max)), projection=projection,
                  pixel_aspect=pixel_aspect, path=str(prim.GetPath()),
                  info={"conform_policy": policy})


def pixel_footprint(camera: Any, distance: float) -> float:
    """Width (scene units) one pixel covers at ``distance`` from a camera,
    perpendicular to the view: the smaller of a pixel's two sides (the image
    centre's; off-axis pixels cover a little less, which CAMERA_CAP_PIXELS
    leaves room for). Orthographic cameras: the same at every distance."""
    w, h = camera.resolution
    per_pixel = min(float(camera.aperture[0]) / w, float(camera.aperture[1]) / h)
    if camera.projection == "orthographic":
        return per_pixel * APERTURE_UNIT
    return max(float(distance), 0.0) * per_pixel / float(camera.focal_length)
