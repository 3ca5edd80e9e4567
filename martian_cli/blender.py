"""Blender scene for MARTIAN renders: the only module that imports `bpy` (lazily, on first use).

Everything here is in a LOCAL frame (world minus an origin chosen by the caller): Blender computes in
float32, and Mars map coordinates are millions of metres. `BlenderScene` is built once per process;
terrain, sun and camera change between frames. Renders come back as linear radiance (W m^-2 sr^-1:
a sun of E W/m^2 on a white Lambertian surface facing it gives E/pi) and depth along the optical axis
(perspective) or below the camera plane (orthographic), NaN where no surface was hit.
"""

from __future__ import annotations

import contextlib
import math
import os
import signal
import sys
import tempfile
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import UserError
from .frames import BLENDER_FROM_OPENCV_CAM, PinholeCamera, sun_direction
from .sun import SUN_ANGLE_DEG

ENGINES = {"cycles": "CYCLES", "workbench": "BLENDER_WORKBENCH"}
DEVICES = ("auto", "cpu", "gpu")
MISS_DEPTH = 1e9  # Cycles writes 1e10 where a pixel saw no surface

_bpy = None
_tmp = None


def _import_bpy():
    """Import bpy once, with Blender's and Mesa's caches in a private temporary folder (not $HOME)."""
    global _bpy, _tmp
    if _bpy is None:
        _tmp = tempfile.TemporaryDirectory(prefix="mars-mbl-blender-")
        for key in ("XDG_CACHE_HOME", "XDG_CONFIG_HOME", "BLENDER_USER_RESOURCES"):
            os.environ[key] = _tmp.name
        import bpy

        _bpy = bpy
    return _bpy


def _oiio():
    """OpenImageIO as bundled inside bpy (reads Blender 5's multi-part EXR)."""
    bpy = _import_bpy()
    site = Path(bpy.utils.resource_path("LOCAL")) / "python" / "lib" / "python3.11" / "site-packages"
    if str(site) not in sys.path:
        sys.path.append(str(site))
    import OpenImageIO

    return OpenImageIO


@contextlib.contextmanager
def _quiet():
    """Silence Blender's C-level progress lines on stdout/stderr during a render."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 1)
        os.dup2(null, 2)
        yield
    finally:
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in (*saved, null):
            os.close(fd)


@contextlib.contextmanager
def _interrupt_after_frame():
    """Ctrl-C during a frame stops the command when the frame ends. Blender runs Cycles through its own
    Python callbacks, which catch a KeyboardInterrupt raised inside them and render on to exit 0; so
    SIGINT only marks the frame here, and the frame's end raises it. A process that ignores SIGINT (a
    background job) keeps ignoring it."""
    if threading.current_thread() is not threading.main_thread() or signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        yield
        return
    hits = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: hits.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
    if hits:
        raise KeyboardInterrupt


@dataclass(frozen=True)
class RenderSettings:
    engine: str = "cycles"  # cycles | workbench (fast preview, not physically shaded)
    device: str = "auto"  # auto | cpu | gpu (Cycles only)
    samples: int = 16  # Cycles samples per pixel
    denoise: bool = False  # OpenImageDenoise after sampling
    sky_fraction: float = 0.05  # sky irradiance on flat ground as a fraction of the sun's irradiance

    def check(self) -> None:
        if self.engine not in ENGINES:
            raise UserError(f"unknown engine {self.engine!r}; use one of: {', '.join(ENGINES)}")
        if self.device not in DEVICES:
            raise UserError(f"unknown device {self.device!r}; use one of: {', '.join(DEVICES)}")
        if self.samples < 1:
            raise UserError(f"--samples {self.samples}: need at least 1 sample per pixel")
        if not 0.0 <= self.sky_fraction <= 1.0:
            raise UserError(f"sky fraction {self.sky_fraction} is outside 0..1")


@dataclass
class HeightField:
    """Elevations on a regular lattice in the local frame: z[r, c] at (x0 + c*spacing, y0 - r*spacing)."""

    z: np.ndarray  # (rows, cols) float, NaN = no data (faces touching it are dropped: holes stay open)
    x0: float
    y0: float
    spacing: float


@dataclass
class Texture:
    """A grayscale reflectance image (0..1) on a north-up grid in the local frame (pixel-is-area)."""

    data: np.ndarray  # (rows, cols)
    x0: float  # left edge
    y0: float  # top edge
    res: float


@dataclass
class Frame:
    radiance: np.ndarray  # (H, W) float32, linear
    depth: np.ndarray  # (H, W) float32 metres, NaN where no surface


def sun_rotation_euler(el_deg: float, az_deg: float) -> tuple[float, float, float]:
    """Blender sun lamp rotation (XYZ Euler) whose local +Z points at the sun (compass azimuth)."""
    return (math.radians(90.0 - el_deg), 0.0, math.radians(180.0 - az_deg))


def perspective_params(cam: PinholeCamera) -> dict:
    """Blender camera data for pinhole intrinsics (sensor_fit AUTO, square pixels)."""
    if abs(cam.fx - cam.fy) > 1e-6 * cam.fx:
        raise UserError(f"camera fx {cam.fx} != fy {cam.fy}: Blender renders square pixels only")
    s = max(cam.width, cam.height)
    sensor = 36.0  # any value: only lens / sensor matters
    return {"lens": cam.fx * sensor / s, "sensor_width": sensor,
            "shift_x": (cam.width / 2 - 0.5 - cam.cx) / s, "shift_y": (cam.cy - cam.height / 2 + 0.5) / s}


class BlenderScene:
    """One Blender scene per process: world, sun, camera and materials made once, terrain swapped in.

    Blender holds one set of data per process: making a new BlenderScene resets it, and the older
    instance refuses to render."""

    _live: "BlenderScene | None" = None

    def __init__(self, settings: RenderSettings):
        settings.check()
        self.settings = settings
        bpy = _import_bpy()
        self.bpy = bpy
        bpy.ops.wm.read_factory_settings(use_empty=True)
        BlenderScene._live = self
        self.scene = sc = bpy.context.scene
        self._workdir = tempfile.TemporaryDirectory(prefix="mars-mbl-frames-")
        sc.render.engine = ENGINES[settings.engine]
        sc.render.resolution_percentage = 100
        # No persistent data: with it, Cycles kept a removed texture whose replacement reused its memory
        # (stale albedo in a map tile). Terrain changes between most frames anyway.
        sc.render.use_persistent_data = False
        sc.render.threads_mode = "AUTO"
        sc.render.film_transparent = True  # no-data holes come out black; the sky still lights the scene
        if settings.engine == "cycles":
            self.device = self._setup_cycles(settings)
        else:
            self.device = "cpu"
            sc.render.filter_size = 0.0  # pixel-centre depth
            sh = sc.display.shading
            sh.light, sh.color_type, sh.show_shadows = "STUDIO", "TEXTURE", True
        sc.view_layers[0].use_pass_z = True
        im = sc.render.image_settings
        im.media_type = "MULTI_LAYER_IMAGE"
        im.color_depth = "32"
        im.exr_codec = "NONE"

        self.world = bpy.data.worlds.new("sky")
        sc.world = self.world
        self._sky = self.world.node_tree.nodes["Background"]
        self._sky.inputs["Color"].default_value = (1.0, 1.0, 1.0, 1.0)
        self.sun = bpy.data.objects.new("sun", bpy.data.lights.new("sun", "SUN"))
        self.sun.data.angle = math.radians(SUN_ANGLE_DEG)
        sc.collection.objects.link(self.sun)
        self.camera = bpy.data.objects.new("camera", bpy.data.cameras.new("camera"))
        self.camera.data.sensor_fit = "AUTO"
        sc.collection.objects.link(self.camera)
        sc.camera = self.camera
        self._image = None
        self._terrain_key = None
        self._objects: list = []
        self._near_mat, near_bsdf = self._material("terrain")
        self._tex_node = self._near_mat.node_tree.nodes.new("ShaderNodeTexImage")
        self._tex_node.interpolation = "Linear"
        self._tex_node.extension = "EXTEND"
        self._near_mat.node_tree.links.new(self._tex_node.outputs["Color"], near_bsdf.inputs["Base Color"])
        self._far_mat, self._far_bsdf = self._material("far_field")

    # ------------------------------------------------------------------------------------- setup
    def _setup_cycles(self, s: RenderSettings) -> str:
        sc = self.scene
        cy = sc.cycles
        cy.samples = s.samples
        cy.use_adaptive_sampling = False
        cy.use_denoising = s.denoise
        cy.seed = 0  # same pose and sun -> same image
        cy.use_animated_seed = False
        cy.max_bounces, cy.diffuse_bounces = 2, 1  # a second bounce changes flat ground by 0.02 %
        cy.glossy_bounces = cy.transmission_bounces = cy.volume_bounces = cy.transparent_max_bounces = 0
        cy.caustics_reflective = cy.caustics_refractive = False
        device = "cpu"
        if s.device in ("auto", "gpu"):
            with _quiet():  # Cycles prints a warning per GPU backend it cannot load
                device = self._enable_gpu()
            if device == "cpu" and s.device == "gpu":
                raise UserError("--device gpu: Cycles found no GPU (CUDA/OptiX/HIP/oneAPI); use --device cpu or auto")
        cy.device = "GPU" if device != "cpu" else "CPU"
        return device

    def _enable_gpu(self) -> str:
        prefs = self.bpy.context.preferences.addons["cycles"].preferences
        for kind in ("OPTIX", "CUDA", "HIP", "ONEAPI", "METAL"):
            try:
                prefs.compute_device_type = kind
            except TypeError:  # backend not compiled into this build
                continue
            prefs.refresh_devices()
            gpus = [d for d in prefs.devices if d.type == kind]
            if gpus:
                for d in prefs.devices:
                    d.use = d.type == kind
                return kind.lower()
        prefs.compute_device_type = "NONE"
        return "cpu"

    def _material(self, name: str):
        """Principled BSDF with roughness 1 and no specular (Lambertian); returns (material, BSDF node)."""
        mat = self.bpy.data.materials.new(name)
        bsdf = mat.node_tree.nodes["Principled BSDF"]
        bsdf.inputs["Roughness"].default_value = 1.0
        bsdf.inputs["Specular IOR Level"].default_value = 0.0
        return mat, bsdf

    # ----------------------------------------------------------------------------------- content
    def set_sun(self, el_deg: float, az_deg: float, irradiance_w_m2: float) -> None:
        self._check_live()
        self.sun.rotation_euler = sun_rotation_euler(el_deg, az_deg)
        self.sun.data.energy = irradiance_w_m2
        # uniform sky radiance L gives flat ground pi*L of irradiance
        self._sky.inputs["Strength"].default_value = self.settings.sky_fraction * irradiance_w_m2 / math.pi
        self.scene.display.light_direction = tuple(sun_direction(el_deg, az_deg))  # Workbench shadows

    def set_terrain(self, near: HeightField, albedo: Texture, far: HeightField | None = None, key=None) -> None:
        """Replace the terrain: `near` textured with `albedo`, `far` (optional, shadows and bounce only)
        with the albedo's mean. A call with the same `key` as the current terrain does nothing."""
        self._check_live()
        if key is not None and key == self._terrain_key:
            return
        bpy = self.bpy
        for ob in self._objects:
            me = ob.data
            bpy.data.objects.remove(ob)
            bpy.data.meshes.remove(me)
        self._objects = []
        self._set_texture(albedo)
        self._objects.append(self._add_mesh("near", near, self._near_mat, albedo))
        if far is not None and np.isfinite(far.z).any():
            mean = float(np.nanmean(albedo.data))
            self._far_bsdf.inputs["Base Color"].default_value = (mean, mean, mean, 1.0)
            self._objects.append(self._add_mesh("far", far, self._far_mat, None))
        self._terrain_key = key

    def _set_texture(self, tex: Texture) -> None:
        bpy = self.bpy
        h, w = tex.data.shape
        if self._image is not None:
            bpy.data.images.remove(self._image)
        img = bpy.data.images.new("albedo", w, h, alpha=False, float_buffer=True, is_data=True)
        img.colorspace_settings.name = "Non-Color"
        g = np.clip(np.nan_to_num(tex.data.astype(np.float32), nan=0.0), 0.0, 1.0)[::-1]  # Blender rows go up
        rgba = np.empty((h, w, 4), np.float32)
        rgba[..., :3] = g[..., None]
        rgba[..., 3] = 1.0
        img.pixels.foreach_set(rgba.ravel())
        img.pack()  # keep it in memory: nothing on disk
        self._image = img
        self._tex_node.image = img

    def _add_mesh(self, name: str, hf: HeightField, mat, tex: Texture | None):
        bpy = self.bpy
        rows, cols = hf.z.shape
        valid = np.isfinite(hf.z)
        index = np.full(hf.z.shape, -1, np.int64)
        index[valid] = np.arange(int(valid.sum()))
        rr, cc = np.nonzero(valid)
        x = hf.x0 + cc * hf.spacing
        y = hf.y0 - rr * hf.spacing
        pos = np.stack([x, y, hf.z[valid]], axis=1).astype(np.float32)
        # quads whose four corners all have data, counter-clockwise seen from above (normals up)
        q = np.stack([index[:-1, :-1], index[1:, :-1], index[1:, 1:], index[:-1, 1:]], axis=-1).reshape(-1, 4)
        q = q[(q >= 0).all(axis=1)]
        me = bpy.data.meshes.new(name)
        me.vertices.add(len(pos))
        me.attributes["position"].data.foreach_set("vector", pos.ravel())
        me.loops.add(q.size)
        me.attributes[".corner_vert"].data.foreach_set("value", q.ravel().astype(np.int32))
        me.polygons.add(len(q))
        me.polygons.foreach_set("loop_start", np.arange(0, q.size, 4, dtype=np.int32))
        if tex is not None:
            th, tw = tex.data.shape
            u = (pos[:, 0] - tex.x0) / (tw * tex.res)
            v = 1.0 - (tex.y0 - pos[:, 1]) / (th * tex.res)
            uv = np.stack([u, v], axis=1)[q.ravel()]
            me.uv_layers.new(name="UVMap").uv.foreach_set("vector", uv.astype(np.float32).ravel())
        me.update(calc_edges=True)
        me.shade_smooth()
        me.materials.append(mat)
        ob = bpy.data.objects.new(name, me)
        self.scene.collection.objects.link(ob)
        return ob

    # ------------------------------------------------------------------------------------ render
    def render_pinhole(self, cam: PinholeCamera, R_world_from_cam: np.ndarray, center_local: np.ndarray,
                       clip_end: float) -> Frame:
        """A perspective frame with OpenCV pose (R_world_from_cam, camera centre in the local frame)."""
        self._check_live()
        cd = self.camera.data
        cd.type = "PERSP"
        for k, v in perspective_params(cam).items():
            setattr(cd, k, v)
        cd.clip_start, cd.clip_end = 0.05, clip_end
        self._place_camera(np.asarray(R_world_from_cam) @ BLENDER_FROM_OPENCV_CAM, center_local)
        return self._render(cam.width, cam.height)

    def render_ortho(self, cx: float, cy: float, z_top: float, width: int, height: int, res: float,
                     clip_end: float) -> Frame:
        """A nadir orthographic frame, north up, pixel centres on a grid of `res` centred at (cx, cy);
        the camera plane is at z = z_top, so depth = z_top - elevation."""
        self._check_live()
        cd = self.camera.data
        cd.type = "ORTHO"
        cd.ortho_scale = max(width, height) * res
        cd.shift_x = cd.shift_y = 0.0
        cd.clip_start, cd.clip_end = 0.0, clip_end
        self._place_camera(np.eye(3), np.array([cx, cy, z_top]))
        return self._render(width, height)

    def _place_camera(self, rot: np.ndarray, loc: np.ndarray) -> None:
        from mathutils import Matrix

        m = np.eye(4)
        m[:3, :3] = rot
        m[:3, 3] = loc
        self.camera.matrix_world = Matrix(m.tolist())

    def _check_live(self) -> None:
        if BlenderScene._live is not self:
            raise RuntimeError("this BlenderScene was replaced by a newer one (one Blender scene per process)")

    def _render(self, width: int, height: int) -> Frame:
        sc = self.scene
        sc.render.resolution_x, sc.render.resolution_y = int(width), int(height)
        path = Path(self._workdir.name) / "frame.exr"
        sc.render.filepath = str(path)
        with _interrupt_after_frame(), _quiet():
            self.bpy.ops.render.render(write_still=True)
        passes = _read_exr(path)
        path.unlink()
        rgba = next(v for k, v in passes.items() if k.endswith("Combined"))
        z = next(v for k, v in passes.items() if k.endswith("Depth"))[..., 0]
        depth = np.where(z < MISS_DEPTH, z, np.nan).astype(np.float32)
        return Frame(rgba[..., :3].mean(axis=2).astype(np.float32), depth)


def _read_exr(path: Path) -> dict[str, np.ndarray]:
    """Blender 5 multilayer EXR: one part per pass, named like 'ViewLayer.Depth'."""
    oiio = _oiio()
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise RuntimeError(f"cannot read render {path}: {oiio.geterror()}")
    out = {}
    try:
        i = 0
        while inp.seek_subimage(i, 0):
            spec = inp.spec()
            name = spec.getattribute("name") or ".".join(spec.channelnames[0].split(".")[:-1])
            out[str(name)] = inp.read_image(i, 0, 0, spec.nchannels, "float")
            i += 1
    finally:
        inp.close()
    return out
