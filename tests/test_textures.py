"""Per-point profiles (the 2D albedo x r/mfp table) and material inputs read
from textures (OpenImageIO's TextureSystem) through bake and evaluation."""

from __future__ import annotations

import math

import numpy as np
import OpenImageIO as oiio
import pytest
from pxr import Gf, Sdf, Usd, UsdGeom, UsdShade, Vt
from scipy import integrate

import pointsss
import scenes
from test_scene_mtlx_bindings import plane_cloud
from pointsss import Burley, Dipole, Integrator, brute_force_exitance
from pointsss.errors import NotFoundError
from pointsss.evaluate import read_exr
from pointsss.profile_table import table_for
from pointsss.profiles import MAX_ALBEDO
from pointsss.scene import load_scene, open_stage
from pointsss.scene.textures import barycentrics, material_values, srgb_to_linear

UP = (0.0, 0.0, 1.0)
KINDS = {"burley": lambda a, l: Burley(a, l, eta=1.3), "dipole": lambda a, l: Dipole.from_albedo_mfp(a, l, 1.3)}
# albedos between the table's nodes, over the whole range
BETWEEN_NODES = [0.0025, 0.0137, 0.305, 0.555, 0.7975, 0.895, 0.9337, 0.97, 0.985, 0.9985]


def radii(mfp: float) -> np.ndarray:
    return np.geomspace(1e-3, 12.0, 500) * mfp


# ---------------------------------------------------------------------------
# the 2D table


@pytest.mark.parametrize("kind", sorted(KINDS))
def test_table_is_the_1d_profile_at_its_nodes(kind: str) -> None:
    table = table_for(kind, 1.3)
    nodes = table.albedo_nodes
    mfp = 0.37
    for a in nodes[1::17]:  # node 0 stands for albedo 0 with the tiny-albedo shape
        ref = KINDS[kind](a, mfp)
        r = radii(mfp)
        # to rounding (the dipole's alpha' is inverted once for mfp 1 and once for this mfp)
        np.testing.assert_allclose(table.rd(r, a, mfp)[:, 0], ref.rd(r)[:, 0], rtol=1e-7)
        np.testing.assert_allclose(table.local_term(r, a, mfp)[:, 0], ref.local_term(r)[:, 0], rtol=1e-7)


@pytest.mark.parametrize("kind", sorted(KINDS))
def test_table_between_nodes_against_the_closed_form(kind: str) -> None:
    """The closed-form profile of that albedo against the table's blend: the
    local term within 0.1 %, Rd within 0.1 % weighted by its energy (r^2 Rd per log r)."""
    mfp = 2.5
    r = radii(mfp)
    for a in BETWEEN_NODES:
        ref = KINDS[kind](a, mfp)
        rd, rd_ref = table_for(kind, 1.3).rd(r, a, mfp)[:, 0], ref.rd(r)[:, 0]
        energy_err = np.sum(np.abs(rd - rd_ref) * r * r) / np.sum(rd_ref * r * r)
        assert energy_err < 1e-3, (a, energy_err)
        t = table_for(kind, 1.3).local_term(r, a, mfp)[:, 0]
        t_ref = ref.local_term(r)[:, 0]
        assert np.max(np.abs(t - t_ref) / t_ref) < 1e-3, a


@pytest.mark.parametrize("kind", sorted(KINDS))
def test_table_normalisation_per_albedo(kind: str) -> None:
    """Int Rd 2 pi r dr of the table equals the albedo (quadrature, at and between nodes)."""
    table = table_for(kind, 1.3)
    mfp = 0.8
    for a in [0.01, 0.2, 0.45, 0.6125, 0.8, 0.91, 0.99, 0.998]:
        assert table.total_reflectance([a] * 3)[0, 0] == pytest.approx(a, rel=1e-12)

        def f(r: float) -> float:
            return float(table.rd(np.array([r]), a, mfp)[0, 0]) * 2.0 * math.pi * r

        edges = [0.0, 1e-4 * mfp, 1e-2 * mfp, 0.1 * mfp, mfp, 5 * mfp, 20 * mfp, 80 * mfp]
        total = sum(integrate.quad(f, lo, hi, limit=200)[0] for lo, hi in zip(edges[:-1], edges[1:]))
        assert total == pytest.approx(a, rel=2e-3), (kind, a, total)
        # the local term's table tends to the total for a disk holding the whole profile
        assert table.local_term([1e6 * mfp], a, mfp, "none")[0, 0] == pytest.approx(a, rel=1e-3)


@pytest.mark.parametrize("kind", sorted(KINDS))
def test_table_albedo_near_zero_and_one(kind: str) -> None:
    table = table_for(kind, 1.3)
    r = radii(1.0)
    # albedo 0 reflects nothing; a tiny albedo scales the limit shape: finite, its own total
    assert np.all(table.rd(r, 0.0, 1.0) == 0.0)
    assert np.all(table.local_term(r, 0.0, 1.0) == 0.0)
    for a in (1e-6, 1e-4, 3e-3):
        rd = table.rd(r, a, 1.0)
        assert np.all(np.isfinite(rd)) and np.all(rd >= 0.0)
        assert table.total_reflectance([a] * 3)[0, 0] == pytest.approx(a, rel=1e-9)
        ref = KINDS[kind](a, 1.0)
        t, t_ref = table.local_term(r, a, 1.0)[:, 0], ref.local_term(r)[:, 0]
        assert np.max(np.abs(t - t_ref) / t_ref) < 2e-3
    # near 1: the last node is MAX_ALBEDO; above it (an albedo of 1) is clamped there
    for a in (0.9989, MAX_ALBEDO, 1.0):
        rd = table.rd(r, a, 1.0)
        assert np.all(np.isfinite(rd)) and np.all(rd > 0.0)
        assert table.total_reflectance([a] * 3)[0, 0] == pytest.approx(min(a, MAX_ALBEDO), rel=1e-9)
    np.testing.assert_allclose(table.rd(r, 1.0, 1.0), table.rd(r, MAX_ALBEDO, 1.0), rtol=0.0)
    ref = KINDS[kind](MAX_ALBEDO, 1.0)
    np.testing.assert_allclose(table.rd(r, MAX_ALBEDO, 1.0)[:, 0], ref.rd(r)[:, 0], rtol=1e-7)


def test_table_scales_with_the_mean_free_path() -> None:
    """Rd(r; A, l) = g_A(r/l) / l^2, per channel with its own parameters."""
    table = table_for("burley", 1.3)
    r = radii(1.0)
    a = np.tile([0.3, 0.6, 0.75], (len(r), 1))  # node albedos
    one = table.rd(r, a, 1.0)
    three = table.rd(3.0 * r, a, 3.0)
    np.testing.assert_allclose(three * 9.0, one, rtol=1e-9)
    per_channel = table.rd(r, a, np.tile([1.0, 2.0, 0.5], (len(r), 1)))
    np.testing.assert_allclose(per_channel[:, 1], Burley(0.6, 2.0).rd(r)[:, 0], rtol=1e-9)
    np.testing.assert_allclose(per_channel[:, 2], Burley(0.75, 0.5).rd(r)[:, 0], rtol=1e-9)


# ---------------------------------------------------------------------------
# the integrator with per-point parameters


def queries(m: int, half: float, seed: int = 5) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.c_[rng.uniform(-half, half, (m, 2)), np.zeros(m)]


@pytest.mark.parametrize("kind", sorted(KINDS))
def test_constant_point_parameters_match_the_constant_profile(kind: str) -> None:
    """The same albedo and mfp at every point: the table path within 0.1 % of the 1D profile's;
    the brute-force sums agree to rounding (node albedos)."""
    albedo, mfp = (0.8, 0.5, 0.3), (0.5, 0.25, 0.1)
    prof = KINDS[kind](albedo, mfp)
    cloud = plane_cloud(0.05, 3.0)
    q = queries(300, 1.0)
    nrm, e = np.tile(UP, (len(q), 1)), np.ones((len(q), 3))
    integ = Integrator(cloud, prof)
    const = integ.exitance(q, nrm, e)
    per_point = integ.exitance_terms(q, nrm, e, albedo=np.tile(albedo, (len(q), 1)),
                                     mfp=np.tile(mfp, (len(q), 1)))["exitance"]
    assert np.max(np.abs(per_point - const) / const) < 1e-3
    bf = brute_force_exitance(cloud, prof, q[:20])
    bf_pp = brute_force_exitance(cloud, prof, q[:20], albedo=albedo, mfp=mfp)
    np.testing.assert_allclose(bf_pp, bf, rtol=1e-9)


def test_each_point_takes_its_own_albedo_and_mfp() -> None:
    """Points with different parameters on one uniformly lit plane: each gets M = A E (its own
    total) far from the edges; the exact sum takes each point's own profile."""
    cloud = plane_cloud(0.04, 4.0, irradiance=2.0)
    rng = np.random.default_rng(11)
    m = 200
    q = queries(m, 0.8)
    albedo = rng.uniform(0.05, 0.99, (m, 3))
    mfp = rng.uniform(0.05, 0.3, (m, 3))
    prof = Burley(0.5, 0.1)  # kind and eta only: the points' own parameters are used
    nrm, e = np.tile(UP, (m, 1)), np.full((m, 3), 2.0)
    got = Integrator(cloud, prof).exitance_terms(q, nrm, e, albedo=albedo, mfp=mfp)["exitance"]
    np.testing.assert_allclose(got, 2.0 * albedo, rtol=0.03)
    # the plain sum is splotchy at spacings near the mfp (what the disk corrects), right on average
    plain = Integrator(cloud, prof, disk=False).exitance_terms(q, nrm, e, albedo=albedo, mfp=mfp)["exitance"]
    assert np.mean(plain / (2.0 * albedo)) == pytest.approx(1.0, abs=0.03)
    # the exact sum with each point's own parameters is the exact sum of that point's own 1D profile
    pp = brute_force_exitance(cloud, prof, q[:6], albedo=albedo[:6], mfp=mfp[:6])
    for i in range(6):
        one = brute_force_exitance(cloud, Burley(albedo[i], mfp[i]), q[i:i + 1])[0]
        np.testing.assert_allclose(pp[i], one, rtol=1e-3)


def test_zero_mfp_channel_is_local_diffuse_per_point() -> None:
    cloud = plane_cloud(0.05, 2.0, irradiance=3.0)
    q = queries(50, 0.5)
    albedo = np.tile([0.4, 0.6, 0.7], (50, 1))
    mfp = np.tile([0.2, 0.0, 0.1], (50, 1))
    e = np.full((50, 3), 3.0)
    res = Integrator(cloud, Burley(0.5, 0.1)).exitance_terms(q, np.tile(UP, (50, 1)), e, albedo=albedo, mfp=mfp)
    np.testing.assert_allclose(res["exitance"][:, 1], 3.0 * 0.6, rtol=1e-12)
    assert np.all(res["global"][:, 1] == 0.0)


def test_per_point_parameters_are_checked() -> None:
    from pointsss.errors import InputError

    cloud = plane_cloud(0.1, 1.0)
    integ = Integrator(cloud, Burley(0.5, 0.1))
    q = queries(4, 0.5)
    nrm, e = np.tile(UP, (4, 1)), np.ones((4, 3))
    with pytest.raises(InputError, match="both or neither"):
        integ.exitance_terms(q, nrm, e, albedo=np.full((4, 3), 0.5))
    with pytest.raises(InputError, match=r"mfp\[2\]"):
        integ.exitance_terms(q, nrm, e, albedo=np.full((4, 3), 0.5), mfp=[[1, 1, 1]] * 2 + [[1, -1, 1]] + [[1, 1, 1]])
    with pytest.raises(InputError, match=r"albedo\[0\]"):
        integ.exitance_terms(q, nrm, e, albedo=np.full((4, 3), np.nan), mfp=np.ones((4, 3)))


# ---------------------------------------------------------------------------
# textures on stages


COLOUR_A = (0.8, 0.5, 0.3)
COLOUR_B = (0.3, 0.6, 0.2)
PLANE = (10.0, 8.0)
MFP = 0.1  # subsurface_radius 1 x subsurface_scale MFP
RES = (36, 24)  # the camera at z = 10 sees 7.2 x 4.8 scene units: a pixel is 0.2 wide


def write_image(path, pixels: np.ndarray, fmt=None) -> str:
    """An image file from an (H, W, C) array (row 0 is the image's top), written by OpenImageIO."""
    h, w, c = pixels.shape
    fmt = fmt or oiio.FLOAT
    spec = oiio.ImageSpec(w, h, c, fmt)
    buf = oiio.ImageBuf(spec)
    buf.set_pixels(oiio.ROI(0, w, 0, h), np.ascontiguousarray(pixels, np.float32))
    assert buf.write(str(path)), oiio.geterror()
    return str(path)


def half_image(path, left=COLOUR_A, right=COLOUR_B, size=64) -> str:
    """Left half (s < 0.5) ``left``, right half ``right``."""
    px = np.empty((size, size, 3), np.float32)
    px[:, : size // 2] = left
    px[:, size // 2:] = right
    return write_image(path, px)


def add_st(mesh: UsdGeom.Mesh, size=PLANE, s_range=(0.0, 1.0)) -> None:
    """primvars:st (vertex): s = s_range along x, t = 0..1 along y over the plane."""
    pts = np.asarray(mesh.GetPointsAttr().Get(), np.float64)
    s = s_range[0] + (s_range[1] - s_range[0]) * (pts[:, 0] / size[0] + 0.5)
    st = np.stack([s, pts[:, 1] / size[1] + 0.5], axis=1)
    pv = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.vertex)
    pv.Set(Vt.Vec2fArray([Gf.Vec2f(*map(float, p)) for p in st]))


def uv_texture(stage, mat_path: str, name: str, file: str, *, colorspace="raw", output="rgb", out_type=None,
               wrap: str | None = None):
    """A UsdUVTexture reading ``file`` at the st primvar (UsdPrimvarReader_float2), under the material;
    ``wrap``: wrapS and wrapT (unauthored: useMetadata, black outside a file without wrap metadata)."""
    reader = UsdShade.Shader.Define(stage, f"{mat_path}/{name}_st")
    reader.CreateIdAttr("UsdPrimvarReader_float2")
    reader.CreateInput("varname", Sdf.ValueTypeNames.Token).Set("st")
    st_out = reader.CreateOutput("result", Sdf.ValueTypeNames.Float2)
    tex = UsdShade.Shader.Define(stage, f"{mat_path}/{name}")
    tex.CreateIdAttr("UsdUVTexture")
    tex.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(Sdf.AssetPath(file))
    tex.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(st_out)
    tex.CreateInput("sourceColorSpace", Sdf.ValueTypeNames.Token).Set(colorspace)
    if wrap is not None:
        tex.CreateInput("wrapS", Sdf.ValueTypeNames.Token).Set(wrap)
        tex.CreateInput("wrapT", Sdf.ValueTypeNames.Token).Set(wrap)
    return tex.CreateOutput(output, out_type or Sdf.ValueTypeNames.Float3)


def textured_plane_stage(path, file: str | None, *, colour=COLOUR_A, colorspace="raw", light=True,
                         input_name="subsurface_color", mfp=MFP) -> str:
    """The plane (st over it) with a standard_surface whose ``input_name`` reads ``file``
    through UsdUVTexture (None: the constant ``colour``), a sun straight down and the camera."""
    stage = scenes.make_stage(path)
    mat = scenes.add_sss_material(stage, "/World/Looks/SSS", color=colour, radius=(1.0, 1.0, 1.0), scale=mfp)
    if file is not None:
        out = uv_texture(stage, "/World/Looks/SSS", "Tex", file, colorspace=colorspace,
                         output="r" if input_name == "subsurface_scale" else "rgb",
                         out_type=Sdf.ValueTypeNames.Float if input_name == "subsurface_scale" else None)
        surf = UsdShade.Shader(stage.GetPrimAtPath("/World/Looks/SSS/Surface"))
        surf.GetInput(input_name).ConnectToSource(out)
    mesh = scenes.add_plane(stage, "/World/Plane", PLANE, 4, material=mat)
    add_st(mesh)
    if light:
        scenes.add_distant_light(stage, "/World/Sun", direction=(0.0, 0.0, -1.0), intensity=1.0)
    scenes.add_camera(stage, "/World/Camera")
    stage.GetRootLayer().Save()
    return str(path)


def render_beauty(stage_path, out) -> dict[str, np.ndarray]:
    (frame,) = pointsss.render(stage_path, 1, out, tiles=(1, 1), spacing=0.05, resolution=RES,
                               time_metadata=False, jobs=1, edge_samples=0)
    return read_exr(frame).channels


def rgb(img) -> np.ndarray:
    return np.stack([img["R"], img["G"], img["B"]], axis=-1)


def columns_far_from_seam(margin_px: int = 10) -> tuple[slice, slice]:
    """Image columns more than ``margin_px`` pixels (x 0.2 scene units) left and right of x = 0."""
    w = RES[0]
    return slice(0, w // 2 - margin_px), slice(w // 2 + margin_px, w)


@pytest.fixture(scope="module")
def half_renders(tmp_path_factory):
    base = tmp_path_factory.mktemp("half")
    tex = half_image(base / "half.exr")
    out = {}
    for name, file, colour in (("textured", tex, COLOUR_A), ("a", None, COLOUR_A), ("b", None, COLOUR_B)):
        stage = textured_plane_stage(base / f"{name}.usda", file, colour=colour)
        out[name] = rgb(render_beauty(stage, base / f"render_{name}"))
    return out


def test_half_textured_plane_equals_the_constant_planes_far_from_the_seam(half_renders):
    left, right = columns_far_from_seam()
    tex, a, b = half_renders["textured"], half_renders["a"], half_renders["b"]
    assert np.all(a[:, left] > 0.0)
    err_left = np.max(np.abs(tex[:, left] / a[:, left] - 1.0))
    err_right = np.max(np.abs(tex[:, right] / b[:, right] - 1.0))
    assert err_left < 0.01 and err_right < 0.01, (err_left, err_right)


def test_half_textured_plane_blends_across_the_seam(half_renders):
    """At the seam the colour lies between the two halves' (per channel, within 1 %)."""
    tex, a, b = half_renders["textured"], half_renders["a"], half_renders["b"]
    w = RES[0] // 2
    seam = tex[:, w - 1:w + 1]
    lo = np.minimum(a[:, w - 1:w + 1], b[:, w - 1:w + 1])
    hi = np.maximum(a[:, w - 1:w + 1], b[:, w - 1:w + 1])
    assert np.all(seam >= 0.99 * lo) and np.all(seam <= 1.01 * hi)


def test_energy_stays_bounded_on_random_textures(tmp_path):
    """Noise in the albedo and in the radius: exitance finite, >= 0 and at most the largest
    albedo times the irradiance (uniform light) everywhere, the seams of every texel included."""
    rng = np.random.default_rng(7)
    colour = rng.uniform(0.0, 1.0, (32, 32, 3)).astype(np.float32)
    scale = rng.uniform(0.02, 0.3, (32, 32, 1)).astype(np.float32)
    stage = scenes.make_stage(tmp_path / "noise.usda")
    mat = scenes.add_sss_material(stage, "/World/Looks/SSS", radius=(1.0, 1.0, 1.0), scale=0.1)
    surf = UsdShade.Shader(stage.GetPrimAtPath("/World/Looks/SSS/Surface"))
    surf.GetInput("subsurface_color").ConnectToSource(
        uv_texture(stage, "/World/Looks/SSS", "Colour", write_image(tmp_path / "colour.exr", colour)))
    surf.GetInput("subsurface_scale").ConnectToSource(
        uv_texture(stage, "/World/Looks/SSS", "Scale", write_image(tmp_path / "scale.exr", scale), output="r",
                   out_type=Sdf.ValueTypeNames.Float))
    mesh = scenes.add_plane(stage, "/World/Plane", PLANE, 4, material=mat)
    add_st(mesh)
    scenes.add_distant_light(stage, "/World/Sun", direction=(0.0, 0.0, -1.0), intensity=1.0)
    scenes.add_camera(stage, "/World/Camera")
    stage.GetRootLayer().Save()
    img = render_beauty(str(tmp_path / "noise.usda"), tmp_path / "render")
    m = np.stack([img[f"sss_local.{c}"] + img[f"sss_global.{c}"] for c in "RGB"], axis=-1)
    e = np.stack([img[f"sss_irradiance.{c}"] for c in "RGB"], axis=-1)
    assert np.all(np.isfinite(m)) and np.all(m >= 0.0)
    assert np.all(m <= 1.02 * MAX_ALBEDO * e)
    assert float(np.std(m[..., 0] / e[..., 0])) > 0.02  # the texture shows


def _values_at_centre(stage_path) -> dict[str, np.ndarray]:
    stage = open_stage(stage_path)
    scene = load_scene(stage, 1)
    mesh = scene.sss_meshes[0]
    idx = [m.prim_path for m in scene.meshes].index(mesh.prim_path)
    tri = np.arange(len(mesh.triangles))
    third = np.full(len(tri), 1.0 / 3.0)
    return material_values(scene.meshes, np.full(len(tri), idx), tri, third, third, np.full(len(tri), 0.01))


def test_srgb_and_linear_colour_spaces(tmp_path):
    """An 8-bit PNG of 128/255: sRGB decodes to srgb_to_linear(128/255), raw reads 128/255;
    UsdUVTexture's ``auto`` takes an 8-bit file as sRGB."""
    png = write_image(tmp_path / "grey.png", np.full((16, 16, 3), 128.0 / 255.0, np.float32), oiio.UINT8)
    want = {"sRGB": float(srgb_to_linear(128.0 / 255.0)), "raw": 128.0 / 255.0,
            "auto": float(srgb_to_linear(128.0 / 255.0))}
    for cs, value in want.items():
        vals = _values_at_centre(textured_plane_stage(tmp_path / f"{cs}.usda", png, colorspace=cs, light=False))
        np.testing.assert_allclose(vals["albedo"], value, rtol=5e-3)  # 8-bit MIP levels round
    assert want["sRGB"] == pytest.approx(0.2158605, rel=1e-5)


def write_mtlx_textured(path, file: str, *, colorspace: str | None, tiled: bool = False) -> str:
    """A standard_surface whose subsurface_color is an ND_image_color3 (or tiledimage) node in a node graph."""
    import MaterialX as mx

    doc = mx.createDocument()
    graph = doc.addNodeGraph("NG_tex")
    img = graph.addNode("tiledimage" if tiled else "image", "colour_map", "color3")
    f = img.addInput("file", "filename")
    f.setValueString(file)
    if colorspace:
        f.setColorSpace(colorspace)
    if tiled:
        img.setInputValue("uvtiling", mx.Vector2(2.0, 1.0))
    graph.addOutput("out", "color3").setConnectedNode(img)
    shader = doc.addNode("standard_surface", "SR_tex", "surfaceshader")
    shader.setInputValue("subsurface", 1.0)
    sc = shader.addInput("subsurface_color", "color3")
    sc.setNodeGraphString("NG_tex")
    sc.setOutputString("out")
    shader.setInputValue("subsurface_radius", mx.Color3(1.0, 1.0, 1.0))
    shader.setInputValue("subsurface_scale", MFP)
    doc.addMaterialNode("M_tex", shader)
    mx.writeToXmlFile(doc, str(path))
    return str(path)


def mtlx_plane_stage(tmp_path, file: str, **kw) -> str:
    (tmp_path / "looks").mkdir(exist_ok=True)
    mtlx = write_mtlx_textured(tmp_path / "looks" / "tex.mtlx", file, **kw)
    stage = scenes.make_stage(tmp_path / "mtlx.usda")
    looks = stage.DefinePrim("/World/Looks")
    looks.GetReferences().AddReference(mtlx)
    mesh = scenes.add_plane(stage, "/World/Plane", PLANE, 4)
    add_st(mesh)
    # the material composes only when pointsss opens the stage (the .mtlx stand-in): bind by path
    UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim()).GetDirectBindingRel().SetTargets(
        [Sdf.Path("/World/Looks/Materials/M_tex")])
    scenes.add_camera(stage, "/World/Camera")
    stage.GetRootLayer().Save()
    return str(tmp_path / "mtlx.usda")


def test_materialx_image_node_path_reads_its_texture(tmp_path):
    """ND_image_color3 in a node graph, file relative to the document, colour space per file input."""
    (tmp_path / "looks" / "textures").mkdir(parents=True)
    write_image(tmp_path / "looks" / "textures" / "grey.png", np.full((8, 8, 3), 128.0 / 255.0, np.float32),
                oiio.UINT8)
    lin = _values_at_centre(mtlx_plane_stage(tmp_path, "textures/grey.png", colorspace="lin_rec709"))
    np.testing.assert_allclose(lin["albedo"], 128.0 / 255.0, rtol=2e-3)
    srgb = _values_at_centre(mtlx_plane_stage(tmp_path, "textures/grey.png", colorspace="srgb_texture"))
    np.testing.assert_allclose(srgb["albedo"], srgb_to_linear(128.0 / 255.0), rtol=2e-3)


def test_materialx_tiledimage_repeats_over_uvtiling(tmp_path):
    """uvtiling (2, 1) of a half image: the colour flips twice across s."""
    (tmp_path / "looks" / "textures").mkdir(parents=True)
    half_image(tmp_path / "looks" / "textures" / "half.exr")
    stage = open_stage(mtlx_plane_stage(tmp_path, "textures/half.exr", colorspace=None, tiled=True))
    scene = load_scene(stage, 1)
    mesh = scene.sss_meshes[0]
    idx = [m.prim_path for m in scene.meshes].index(mesh.prim_path)
    # points at s = 0.1, 0.35, 0.6, 0.85 (x over the plane), t = 0.5
    xs = (np.array([0.1, 0.35, 0.6, 0.85]) - 0.5) * PLANE[0]
    pts = np.c_[xs, np.zeros(4), np.zeros(4)]
    hit = _triangles_under(mesh, pts)
    u, v = barycentrics(mesh, hit, pts)
    vals = material_values(scene.meshes, np.full(4, idx), hit, u, v, np.full(4, 0.01))
    np.testing.assert_allclose(vals["albedo"], [COLOUR_A, COLOUR_B, COLOUR_A, COLOUR_B], rtol=1e-3)


def _triangles_under(mesh, pts: np.ndarray) -> np.ndarray:
    """The triangle of a flat z = 0 mesh under each point (brute force)."""
    p = np.asarray(mesh.points)[np.asarray(mesh.triangles)][..., :2]
    out = np.full(len(pts), -1)
    for i, q in enumerate(pts[:, :2]):
        a, b, c = p[:, 0], p[:, 1], p[:, 2]

        def side(x, y):
            return (y[:, 0] - x[:, 0]) * (q[1] - x[:, 1]) - (y[:, 1] - x[:, 1]) * (q[0] - x[:, 0])

        s1, s2, s3 = side(a, b), side(b, c), side(c, a)
        inside = ((s1 >= 0) & (s2 >= 0) & (s3 >= 0)) | ((s1 <= 0) & (s2 <= 0) & (s3 <= 0))
        out[i] = int(np.flatnonzero(inside)[0])
    return out


def test_missing_texture_names_material_input_and_file(tmp_path):
    stage = textured_plane_stage(tmp_path / "missing.usda", str(tmp_path / "nowhere" / "albedo.exr"))
    with pytest.raises(NotFoundError) as err:
        pointsss.bake(stage, 1, tmp_path / "cloud", spacing=0.2)
    text = str(err.value)
    assert "/World/Looks/SSS" in text and "subsurface_color" in text and "albedo.exr" in text
    from pointsss.cli.main import main

    assert main(["bake", stage, "--frame", "1", "--out", str(tmp_path / "cloud2"), "--spacing", "0.2"]) == 4
    assert not (tmp_path / "cloud2" / "manifest.json").exists()


def test_textured_scale_sets_the_bake_density_from_its_minimum(tmp_path):
    """A subsurface_scale texture from 0.05 to 0.4: the spacing follows the smallest mfp (0.05)."""
    scale = np.full((8, 8, 1), 0.4, np.float32)
    scale[:4, :4] = 0.05
    stage = textured_plane_stage(tmp_path / "scale.usda", write_image(tmp_path / "scale.exr", scale),
                                 input_name="subsurface_scale")
    res = pointsss.bake(stage, 1, tmp_path / "cloud", samples_per_mfp=2.0)
    (group,) = res.manifest["groups"]
    assert group["density"]["mfp_min"] == pytest.approx(0.05, rel=1e-6)
    assert group["material"]["textures"]["subsurface_scale"]["node_id"] == "UsdUVTexture"


def test_uniform_texture_renders_as_the_constant_material_across_a_shadow_edge(tmp_path):
    """A texture holding the constant colour everywhere: the per-point path (table, lookups, edge
    correction scaled by the point's own local term) gives the constant material's picture within
    0.5 % at every pixel, across the shadow of a box."""
    uniform = write_image(tmp_path / "uniform.exr", np.broadcast_to(np.float32(COLOUR_A), (16, 16, 3)).copy())
    frames = {}
    for name, file in (("textured", uniform), ("constant", None)):
        path = tmp_path / f"{name}.usda"
        textured_plane_stage(path, file, light=False)
        stage = Usd.Stage.Open(str(path))
        scenes.add_box(stage, "/World/Box", size=(2.0, 8.0, 0.5), center=(0.0, 0.0, 1.0))
        scenes.add_distant_light(stage, "/World/Sun", direction=(0.3, 0.0, -1.0), intensity=1.0)
        stage.GetRootLayer().Save()
        (frame,) = pointsss.render(str(path), 1, tmp_path / f"render_{name}", tiles=(1, 1), spacing=0.05,
                                   resolution=RES, time_metadata=False, jobs=1)
        frames[name] = rgb(read_exr(frame).channels)
    tex, const = frames["textured"], frames["constant"]
    lit = const > 1e-3 * const.max()
    assert lit.mean() > 0.5 and (~lit).any()  # a shadow in the frame
    np.testing.assert_allclose(tex[lit], const[lit], rtol=5e-3)
    assert np.max(np.abs(tex - const)) <= 5e-3 * const.max()


def test_unreadable_texture_and_folder_are_stage_errors(tmp_path):
    from pointsss.cli.main import main

    bad = tmp_path / "broken.exr"
    bad.write_bytes(b"\x76\x2f\x31\x01 not an exr at all" * 8)
    stage = textured_plane_stage(tmp_path / "broken.usda", str(bad))
    assert main(["bake", stage, "--frame", "1", "--out", str(tmp_path / "c1"), "--spacing", "0.2"]) == 3
    folder = tmp_path / "folder.exr"
    folder.mkdir()
    stage = textured_plane_stage(tmp_path / "folder.usda", str(folder))
    with pytest.raises(pointsss.errors.StageError, match="is not a file"):
        pointsss.bake(stage, 1, tmp_path / "c2", spacing=0.2)


def test_non_finite_and_huge_textured_values_are_refused(tmp_path):
    from pointsss.errors import InputError, StageError

    nan = np.full((8, 8, 3), 0.5, np.float32)
    nan[2, 3] = np.nan
    stage = textured_plane_stage(tmp_path / "nan.usda", write_image(tmp_path / "nan.exr", nan))
    with pytest.raises(StageError, match="non-finite texels"):
        _values_at_centre(stage)
    huge = np.full((8, 8, 1), 1e30, np.float32)
    stage = textured_plane_stage(tmp_path / "huge.usda", write_image(tmp_path / "huge.exr", huge),
                                 input_name="subsurface_scale")
    with pytest.raises(InputError, match="subsurface_scale from .*huge.exr.*outside the range"):
        pointsss.bake(stage, 1, tmp_path / "c", spacing=0.2)


def test_textured_material_on_a_mesh_without_st_names_mesh_and_material(tmp_path):
    from pointsss.errors import StageError

    stage = scenes.make_stage(tmp_path / "nost.usda")
    mat = scenes.add_sss_material(stage, "/World/Looks/SSS", radius=(1.0, 1.0, 1.0), scale=MFP)
    surf = UsdShade.Shader(stage.GetPrimAtPath("/World/Looks/SSS/Surface"))
    surf.GetInput("subsurface_color").ConnectToSource(
        uv_texture(stage, "/World/Looks/SSS", "Tex", half_image(tmp_path / "half.exr")))
    scenes.add_plane(stage, "/World/Plane", PLANE, 4, material=mat)
    stage.GetRootLayer().Save()
    with pytest.raises(StageError, match=r"mesh /World/Plane: material /World/Looks/SSS .*primvars:st \(none authored\)"):
        _values_at_centre(str(tmp_path / "nost.usda"))


def test_texture_outside_the_roots_is_refused_for_a_service(tmp_path):
    from pointsss.errors import PermissionDeniedError
    from pointsss.scene.layers import open_confined_stage

    inside, outside = tmp_path / "shot", tmp_path / "elsewhere"
    inside.mkdir()
    outside.mkdir()
    tex = write_image(outside / "grey.exr", np.full((4, 4, 3), 0.5, np.float32))
    stage = textured_plane_stage(inside / "uv.usda", tex)
    with pytest.raises(PermissionDeniedError, match=r"Tex\.inputs:file .*grey\.exr.*outside the roots"):
        open_confined_stage(stage, [str(inside)])
    inside_tex = write_image(inside / "grey.exr", np.full((4, 4, 3), 0.5, np.float32))
    checked = open_confined_stage(textured_plane_stage(inside / "ok.usda", inside_tex), [str(inside)])
    assert any(a.endswith("grey.exr") for a in checked.assets)


def test_udim_tiles_are_read_by_their_st(tmp_path):
    """<UDIM> files: s in [0, 1) reads tile 1001, s in [1, 2) tile 1002 (faceVarying st here)."""
    (tmp_path / "tex").mkdir()
    write_image(tmp_path / "tex" / "col.1001.exr", np.broadcast_to(np.float32(COLOUR_A), (8, 8, 3)).copy())
    write_image(tmp_path / "tex" / "col.1002.exr", np.broadcast_to(np.float32(COLOUR_B), (8, 8, 3)).copy())
    path = textured_plane_stage(tmp_path / "udim.usda", str(tmp_path / "tex" / "col.<UDIM>.exr"), light=False)
    stage = Usd.Stage.Open(path)
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Plane"))
    pts = np.asarray(mesh.GetPointsAttr().Get(), np.float64)
    corners = np.asarray(mesh.GetFaceVertexIndicesAttr().Get())
    st = np.stack([2.0 * (pts[corners, 0] / PLANE[0] + 0.5), pts[corners, 1] / PLANE[1] + 0.5], axis=1)
    pv = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                                  UsdGeom.Tokens.faceVarying)
    pv.Set(Vt.Vec2fArray([Gf.Vec2f(*map(float, p)) for p in st]))
    stage.GetRootLayer().Save()
    scene = load_scene(open_stage(path), 1)
    m = scene.sss_meshes[0]
    idx = [x.prim_path for x in scene.meshes].index(m.prim_path)
    xs = np.array([-3.0, -1.0, 1.0, 3.0])  # s = 0.2, 0.8, 1.2, 1.8
    p = np.c_[xs, np.zeros(4), np.zeros(4)]
    tri = _triangles_under(m, p)
    u, v = barycentrics(m, tri, p)
    vals = material_values(scene.meshes, np.full(4, idx), tri, u, v, np.full(4, 0.01))
    np.testing.assert_allclose(vals["albedo"], [COLOUR_A, COLOUR_A, COLOUR_B, COLOUR_B], rtol=1e-3)


def test_textured_weight_and_radius_per_point(tmp_path):
    """subsurface (the weight) and subsurface_radius read from textures: per point their values,
    the mean free path radius x scale (clamp and repeat wraps: no black border on a 4 x 4 image)."""
    weight = write_image(tmp_path / "w.exr", np.full((4, 4, 1), 0.25, np.float32))
    radius = write_image(tmp_path / "r.exr", np.broadcast_to(np.float32([2.0, 1.0, 0.5]), (4, 4, 3)).copy())
    path = textured_plane_stage(tmp_path / "wr.usda", None, light=False)
    stage = Usd.Stage.Open(path)
    surf = UsdShade.Shader(stage.GetPrimAtPath("/World/Looks/SSS/Surface"))
    surf.GetInput("subsurface").ConnectToSource(
        uv_texture(stage, "/World/Looks/SSS", "W", weight, output="r", out_type=Sdf.ValueTypeNames.Float,
                   wrap="clamp"))
    surf.GetInput("subsurface_radius").ConnectToSource(uv_texture(stage, "/World/Looks/SSS", "R", radius,
                                                                  wrap="repeat"))
    stage.GetRootLayer().Save()
    vals = _values_at_centre(path)
    np.testing.assert_allclose(vals["weight"], 0.25, rtol=1e-6)
    np.testing.assert_allclose(vals["mfp"], np.broadcast_to(np.array([2.0, 1.0, 0.5]) * MFP, vals["mfp"].shape),
                               rtol=1e-6)
    np.testing.assert_allclose(vals["albedo"], np.broadcast_to(COLOUR_A, vals["albedo"].shape), rtol=1e-6)


@pytest.mark.parametrize("form", ["openpbr", "pxr"])
def test_openpbr_and_pxr_surface_textured_inputs(tmp_path, form):
    """OpenPBR: subsurface_color and the float subsurface_radius from textures (x the colour
    radius scale); PxrSurface: subsurfaceColor and subsurfaceDmfp (mm) from textures."""
    colour = write_image(tmp_path / "c.exr", np.broadcast_to(np.float32(COLOUR_B), (4, 4, 3)).copy())
    length = write_image(tmp_path / "l.exr", np.full((4, 4, 1), 0.5, np.float32))
    stage = scenes.make_stage(tmp_path / f"{form}.usda", meters_per_unit=0.01)
    mat = scenes.add_sss_material(stage, "/World/Looks/SSS", form, color=(0.1, 0.1, 0.1), radius=(1.0, 0.5, 0.25),
                                  scale=2.0)
    surf = UsdShade.Shader(stage.GetPrimAtPath("/World/Looks/SSS/Surface"))
    names = ("subsurface_color", "subsurface_radius") if form == "openpbr" else ("subsurfaceColor", "subsurfaceDmfp")
    surf.GetInput(names[0]).ConnectToSource(uv_texture(stage, "/World/Looks/SSS", "C", colour, wrap="clamp"))
    surf.GetInput(names[1]).ConnectToSource(uv_texture(stage, "/World/Looks/SSS", "L", length, output="r",
                                                       out_type=Sdf.ValueTypeNames.Float, wrap="clamp"))
    mesh = scenes.add_plane(stage, "/World/Plane", PLANE, 4, material=mat)
    add_st(mesh)
    stage.GetRootLayer().Save()
    vals = _values_at_centre(str(tmp_path / f"{form}.usda"))
    np.testing.assert_allclose(vals["albedo"], np.broadcast_to(COLOUR_B, vals["albedo"].shape), rtol=1e-6)
    # OpenPBR: scene units; PxrSurface: mm, 10 mm per scene unit at metersPerUnit 0.01
    unit = 1.0 if form == "openpbr" else 0.1
    want = 0.5 * np.array([1.0, 0.5, 0.25]) * unit
    np.testing.assert_allclose(vals["mfp"], np.broadcast_to(want, vals["mfp"].shape), rtol=1e-6)


def test_bake_density_follows_the_part_of_the_texture_the_mesh_reads(tmp_path):
    """A scale texture of 0.05 on its left half and 0.4 on its right, on a plane whose st covers
    only s in [0.6, 1] (more than the filter's texel from the half): the spacing follows 0.4, not
    the image's 0.05."""
    scale = np.full((16, 16, 1), 0.4, np.float32)
    scale[:, :8] = 0.05
    path = textured_plane_stage(tmp_path / "part.usda", write_image(tmp_path / "scale.exr", scale),
                                input_name="subsurface_scale")
    stage = Usd.Stage.Open(path)
    add_st(UsdGeom.Mesh(stage.GetPrimAtPath("/World/Plane")), s_range=(0.6, 1.0))
    stage.GetRootLayer().Save()
    res = pointsss.bake(path, 1, tmp_path / "cloud", samples_per_mfp=1.0)
    (group,) = res.manifest["groups"]
    assert group["density"]["mfp_min"] == pytest.approx(0.4, rel=1e-6)


def test_a_texture_rewritten_on_disk_is_read_again(tmp_path):
    """A long-lived process (a service) sees a texture's new pixels once the file changed."""
    import os

    tex = tmp_path / "grey.exr"
    write_image(tex, np.full((64, 64, 3), 0.25, np.float32))  # wide enough for the black border
    path = textured_plane_stage(tmp_path / "s.usda", str(tex), light=False)
    np.testing.assert_allclose(_values_at_centre(path)["albedo"], 0.25, rtol=1e-6)
    write_image(tex, np.full((64, 64, 3), 0.5, np.float32))
    os.utime(tex, ns=(os.stat(tex).st_atime_ns, os.stat(tex).st_mtime_ns + 10**9))
    np.testing.assert_allclose(_values_at_centre(path)["albedo"], 0.5, rtol=1e-6)


@pytest.mark.parametrize("interpolation", ["vertex", "faceVarying"])
def test_subdivision_surface_st_is_refined_with_the_surface(tmp_path, interpolation):
    """A Catmull-Clark plane with st (linear over it): the refined surface's st is linear per face,
    so the half texture gives each half's colour at points on the limit surface."""
    tex = half_image(tmp_path / "half.exr")
    path = textured_plane_stage(tmp_path / "cc.usda", tex, light=False)
    stage = Usd.Stage.Open(path)
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Plane"))
    mesh.GetSubdivisionSchemeAttr().Set("catmullClark")
    if interpolation == "faceVarying":
        pts = np.asarray(mesh.GetPointsAttr().Get(), np.float64)
        corners = np.asarray(mesh.GetFaceVertexIndicesAttr().Get())
        st = np.stack([pts[corners, 0] / PLANE[0] + 0.5, pts[corners, 1] / PLANE[1] + 0.5], axis=1)
        pv = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                                      UsdGeom.Tokens.faceVarying)
        pv.Set(Vt.Vec2fArray([Gf.Vec2f(*map(float, p)) for p in st]))
    stage.GetRootLayer().Save()
    scene = load_scene(open_stage(path), 1, subdiv_level=2)
    m = scene.sss_meshes[0]
    assert m.st is not None and m.info["st"].startswith("authored")
    assert len(m.triangles) == 32 * 16  # 16 quads, 2 levels, 2 triangles a quad
    idx = [x.prim_path for x in scene.meshes].index(m.prim_path)
    xs = np.array([-3.0, -1.5, 1.5, 3.0])
    p = np.c_[xs, np.zeros(4), np.zeros(4)]
    tri = _triangles_under(m, p)
    u, v = barycentrics(m, tri, p)
    vals = material_values(scene.meshes, np.full(4, idx), tri, u, v, np.full(4, 0.01))
    np.testing.assert_allclose(vals["albedo"], [COLOUR_A, COLOUR_A, COLOUR_B, COLOUR_B], rtol=1e-3)
    # on the flat grid the limit surface keeps the linear parametrisation: st is x / W + 1/2 there
    from pointsss.scene.textures import st_and_scale

    st, _scale = st_and_scale(m, tri, u, v)
    np.testing.assert_allclose(st[:, 0], xs / PLANE[0] + 0.5, atol=2e-3)


def test_materialx_textured_shot_renders_as_its_constant_colour(tmp_path):
    """End to end through the .mtlx stand-in (the tiles read the stage again): an ND_image of one
    colour renders as the constant material of that colour, within 0.5 %."""
    (tmp_path / "looks" / "textures").mkdir(parents=True)
    write_image(tmp_path / "looks" / "textures" / "a.exr", np.broadcast_to(np.float32(COLOUR_A), (64, 64, 3)).copy())
    path = mtlx_plane_stage(tmp_path, "textures/a.exr", colorspace="lin_rec709")
    stage = Usd.Stage.Open(path)
    scenes.add_distant_light(stage, "/World/Sun", direction=(0.0, 0.0, -1.0), intensity=1.0)
    stage.GetRootLayer().Save()
    tex = rgb(render_beauty(path, tmp_path / "render"))
    const = rgb(render_beauty(textured_plane_stage(tmp_path / "const.usda", None), tmp_path / "render_c"))
    np.testing.assert_allclose(tex, const, rtol=5e-3)
