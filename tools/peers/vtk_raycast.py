#!/usr/bin/env python3
"""Peer benchmark: VTK's GPU ray-cast volume mapper with a 2D transfer function, rendering the
scene of a voxmix model file (SPEC §3–§5). Prints ONE JSON object on stdout; notes go to stderr.

    python3 tools/peers/vtk_raycast.py --raw VOL.raw --dims X,Y,Z --type uint8|uint16|int16|float32
        [--spacing sx,sy,sz] --model MODEL.json --width W --height H --step S --frames N
        [--camera CAMERA.json] [--out OUT.png] [--y-axis vtk-gradient|feature] [--tf-size 512]
        [--geometry cells|points]

Offscreen OpenGL: unless VTK_DEFAULT_OPENGL_WINDOW is already set, this script asks VTK for its
EGL render window (vtkEGLRenderWindow), which on a machine without a GPU is Mesa's llvmpipe (the
VTK 9.4+ pip wheels carry EGL support; Mesa's libEGL comes with libegl-mesa0/libgl1-mesa-dri, see
setup.sh). The JSON's "renderer" is the GL_RENDERER string VTK reports.

How the voxmix scene maps onto VTK (read from VTK's source, Rendering/VolumeOpenGL2:
vtkVolumeShaderComposer.h, vtkVolumeTexture.cxx, vtkOpenGLVolumeTransferFunction2D.cxx):

* Geometry ("--geometry cells", the default). The voxels are given to VTK as CELL data of an
  image of (nx+1)·(ny+1)·(nz+1) points with origin 0: VTK's volume box is then SPEC §1's box
  [0, n·s], its 3D texture has texel centres at the voxel centres (i + ½)·s, and clamp-to-edge
  reproduces SPEC §4's clamped features in the outer half-voxel shell. "--geometry points"
  (VTK's usual point data, origin s/2) puts the samples at the same places but VTK's box is
  then the region of voxel centres, half a voxel smaller on every side — visible where an ETF
  covers the air at the box faces (headsq: 27 dB against voxmix, cells: 54 dB).
* TF axes. With a 2D TF VTK looks up texture2D(tf, (s, t)) with
  s = the scalar mapped to [0, 1] over the data's range (exactly value' for float data; for
  integer data VTK's scale/bias assumes 2^bits rather than 2^bits − 1 steps, so
  s = (κ·v − vmin)/(vmax − vmin) with κ = 256/255 for uint8, 65536/65535 for uint16,
  32768/32767 for int16 — corrected for here), and
  t = clamp(κ·|∇v|·avg_spacing / (0.25·(vmax − vmin)), 0, 1) ("--y-axis vtk-gradient", the
  default): VTK's own gradient — central differences of the interpolated field at the sample
  point, ±1/(n−1) in texture coordinates, divided by 2·spacing/avg_spacing — in scalar units per
  AVERAGE spacing, normalized by a quarter of the data range. Converted to voxmix's axis,
  gradient' = t·0.25·(vmax − vmin)/κ · min_spacing/avg_spacing / ((vmax_m − vmin_m)·gradient_max_m)
  (the _m values from the model file). Gradients steeper than t = 1 are clamped by VTK.
  "--y-axis feature" instead gives VTK a second point array, voxmix's own per-voxel gradient'
  (SPEC §2, numpy), as the TF's y axis (vtkGPUVolumeRayCastMapper::SetTransfer2DYAxisArray);
  VTK maps it to [0, 1] over its range and interpolates it trilinearly — SPEC §4's model exactly,
  at the cost of a second 3D texture fetch instead of VTK's six gradient fetches.
* TF texels. The TF image (tf-size², RGBA float, linear filtering, clamp to edge) is sampled at
  texel centres: texel (i, j) holds the ETF sum at s = (i + ½)/W, t = (j + ½)/H converted to
  (value', gradient') as above: RGB = Σ τ_j c_j / Σ τ_j, A = 1 − exp(−Σ τ_j · step).
* Opacity. VTK applies NO opacity correction to a 2D TF (unlike its 1D scalar-opacity table,
  which is corrected by sample_distance / ScalarOpacityUnitDistance): the texel's alpha is used
  as the alpha of one sample. So A is baked for one sample of length step (in units of the
  smallest spacing, SPEC §1): A = 1 − exp(−τ·step) — the exact absorption of a segment with
  constant τ; ScalarOpacityUnitDistance is set to the smallest spacing anyway (it has no effect
  here). VTK composites front to back with premultiplied colour rgb·A, as voxmix's piecewise-
  constant model does; it stops a ray once its alpha exceeds 1 − 1/255 (voxmix: T ≤ 1/1000).
* Sampling: sample distance = step × smallest spacing (world units), AutoAdjustSampleDistances
  off, no jittering, image sample distance 1, linear interpolation, no shading, black
  background, no multisampling. Colour and alpha of the TF are interpolated separately
  (voxmix integrates the ETFs analytically) — a small difference at coarse steps.
* Camera: the SPEC §5 camera file if given, else voxmix's default camera (perspective 30°,
  focal point at the box centre, view up +y, from −z at the distance where the z = 0 face fills
  80% of the height, or width if tighter — src/render/camera.rs: default_for_box). VTK's view
  angle is vertical, like SPEC §5's.

Timing: frame 0 (shader compilation, texture upload) is a warm-up and excluded; each timed frame
is renWin.Render() followed by renWin.WaitForCompletion() (glFinish), so the GPU — here the
llvmpipe threads — has really finished; no pixel read-back is timed. seconds_per_frame is the
mean over the timed frames; the median and minimum are reported too.
"""

import argparse
import json
import math
import os
import statistics
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import features as feat  # noqa: E402  (tools/peers/features.py: SPEC §1–§2 in numpy)

# Scale quirk of VTK's integer textures (see module doc): s = (κ·v − vmin)/(vmax − vmin).
KAPPA = {"uint8": 256.0 / 255.0, "int8": 128.0 / 127.0, "uint16": 65536.0 / 65535.0,
         "int16": 32768.0 / 32767.0, "float32": 1.0, "float64": 1.0}


def fail(msg):
    print(f"vtk_raycast.py: error: {msg}", file=sys.stderr)
    sys.exit(2)


def note(msg):
    print(f"vtk_raycast.py: {msg}", file=sys.stderr)


def load_json(path, what):
    try:
        with open(path, "r", encoding="utf-8") as f:
            return json.load(f)
    except OSError as e:
        fail(f"cannot read {what} file {path}: {e}")
    except json.JSONDecodeError as e:
        fail(f"{what} file {path}: not valid JSON: {e}")


def num_list(obj, path, field, n):
    v = obj.get(field) if isinstance(obj, dict) else None
    if not (isinstance(v, list) and len(v) == n and all(isinstance(x, (int, float)) for x in v)):
        fail(f"model file {path}: `{field}` must be a list of {n} numbers, got {v!r}")
    if not all(math.isfinite(x) for x in v):
        fail(f"model file {path}: `{field}` has a non-finite number")
    return [float(x) for x in v]


def load_model(path):
    """The model's feature space and its visible ETFs (mean, inverse covariance, colour, opacity)."""
    m = load_json(path, "model")
    if not isinstance(m, dict) or m.get("format") != "voxmix-model":
        fail(f"model file {path}: `format` must be \"voxmix-model\"")
    fs = m.get("feature_space")
    if not isinstance(fs, dict):
        fail(f"model file {path}: missing `feature_space` object")
    vr = num_list(fs, path, "value_range", 2)
    gmax = fs.get("gradient_max")
    if not isinstance(gmax, (int, float)) or not gmax > 0 or not math.isfinite(gmax):
        fail(f"model file {path}: `feature_space.gradient_max` must be a positive number")
    if not vr[1] > vr[0]:
        fail(f"model file {path}: `feature_space.value_range` must be increasing")
    comps = m.get("components")
    if not isinstance(comps, list) or not comps:
        fail(f"model file {path}: `components` must be a non-empty list")
    etfs = []
    for i, c in enumerate(comps):
        if not isinstance(c, dict):
            fail(f"model file {path}: components[{i}] must be an object")
        if c.get("visible", True) is False:
            continue
        mean = np.array(num_list(c, path, "mean", 2))
        cov = c.get("covariance")
        if not (isinstance(cov, list) and len(cov) == 2 and all(
                isinstance(r, list) and len(r) == 2 and all(
                    isinstance(x, (int, float)) and math.isfinite(x) for x in r) for r in cov)):
            fail(f"model file {path}: components[{i}].covariance must be a 2x2 list of numbers")
        cov = np.array(cov, dtype=np.float64)
        cov = 0.5 * (cov + cov.T)
        if not (cov[0, 0] > 0 and np.linalg.det(cov) > 0):
            fail(f"model file {path}: components[{i}].covariance is not positive definite")
        color = num_list(c, path, "color", 3)
        op = c.get("opacity", c.get("weight"))
        if not isinstance(op, (int, float)) or op < 0 or not math.isfinite(op):
            fail(f"model file {path}: components[{i}].opacity must be a number >= 0")
        etfs.append((mean, np.linalg.inv(cov), np.array(color), float(op)))
    if not etfs:
        fail(f"model file {path}: no visible component")
    return vr, float(gmax), etfs


def etf_table(etfs, value, grad, step):
    """RGBA over a (H, W) grid of feature points: RGB = Στc/Στ, A = 1 − exp(−Στ·step)."""
    tau = np.zeros(value.shape)
    emit = np.zeros(value.shape + (3,))
    for mean, icov, color, op in etfs:
        dx, dy = value - mean[0], grad - mean[1]
        q = icov[0, 0] * dx * dx + 2.0 * icov[0, 1] * dx * dy + icov[1, 1] * dy * dy
        t = op * np.exp(-0.5 * q)
        tau += t
        emit += t[..., None] * color
    rgb = np.where(tau[..., None] > 0, emit / np.maximum(tau, 1e-300)[..., None], 0.0)
    a = -np.expm1(-tau * step)
    return np.concatenate([rgb, a[..., None]], axis=-1)


def default_camera(extent, width, height):
    """voxmix's default camera (src/render/camera.rs: Camera::default_for_box)."""
    c = [0.5 * e for e in extent]
    aspect = width / height
    t = math.tan(math.radians(15.0))
    half = max(0.5 * extent[1], 0.5 * extent[0] / aspect, 1e-300)
    return {"projection": "perspective", "position": [c[0], c[1], -half / (0.8 * t)],
            "focal_point": c, "view_up": [0.0, 1.0, 0.0], "view_angle_deg": 30.0,
            "width": width, "height": height}


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--raw", required=True)
    p.add_argument("--dims", required=True, help="X,Y,Z")
    p.add_argument("--type", required=True, choices=["uint8", "uint16", "int16", "float32"])
    p.add_argument("--endian", default="little", choices=["little", "big"])
    p.add_argument("--spacing", default="1,1,1")
    p.add_argument("--model", required=True)
    p.add_argument("--width", type=int, required=True)
    p.add_argument("--height", type=int, required=True)
    p.add_argument("--step", type=float, required=True, help="in units of the smallest spacing")
    p.add_argument("--frames", type=int, required=True, help="frames rendered, first is warm-up")
    p.add_argument("--camera")
    p.add_argument("--out", help="PNG of the last frame")
    p.add_argument("--y-axis", default="vtk-gradient", choices=["vtk-gradient", "feature"])
    p.add_argument("--tf-size", type=int, default=512, help="2D TF texture is tf-size squared")
    p.add_argument("--geometry", default="cells", choices=["points", "cells"],
                   help="voxels as VTK point data (box = voxel centres) or cell data")
    a = p.parse_args()

    try:
        dims = feat.parse_triple(a.dims, "--dims", int)
        spacing = feat.parse_triple(a.spacing, "--spacing", float)
    except ValueError as e:
        fail(str(e))
    if a.width < 1 or a.height < 1 or a.frames < 2 or not a.step > 0 or a.tf_size < 2:
        fail("--width/--height >= 1, --frames >= 2 (the first is a warm-up), --step > 0, "
             "--tf-size >= 2")
    vr_m, gmax_m, etfs = load_model(a.model)
    try:
        vol = feat.read_raw(a.raw, dims, a.type, a.endian)
    except (ValueError, OSError) as e:
        fail(str(e))
    vmin, vmax = float(vol.min()), float(vol.max())
    if not vmax > vmin:
        fail(f"raw file {a.raw}: the volume is constant")
    if abs(vmin - vr_m[0]) > 1e-6 * (vmax - vmin) or abs(vmax - vr_m[1]) > 1e-6 * (vmax - vmin):
        note(f"the model's value_range {vr_m} differs from this volume's [{vmin}, {vmax}]; "
             "using the model's normalization for the TF")
    min_sp = min(spacing)
    avg_sp = sum(spacing) / 3.0
    extent = [n * s for n, s in zip(dims, spacing)]

    cam = default_camera(extent, a.width, a.height)
    if a.camera:
        cf = load_json(a.camera, "camera")
        for f in ("position", "focal_point", "view_up"):
            v = cf.get(f) if isinstance(cf, dict) else None
            if not (isinstance(v, list) and len(v) == 3 and all(isinstance(x, (int, float))
                                                                 for x in v)):
                fail(f"camera file {a.camera}: `{f}` must be a list of 3 numbers")
        proj = cf.get("projection", "perspective")
        if proj not in ("perspective", "orthographic"):
            fail(f"camera file {a.camera}: `projection` must be perspective or orthographic")
        if proj == "orthographic" and not isinstance(cf.get("parallel_scale"), (int, float)):
            fail(f"camera file {a.camera}: orthographic cameras need `parallel_scale`")
        cam = dict(cam, **{k: cf[k] for k in cf if k in ("projection", "position", "focal_point",
                                                         "view_up", "view_angle_deg",
                                                         "parallel_scale")})
        if (cf.get("width"), cf.get("height")) != (a.width, a.height):
            note(f"camera file says {cf.get('width')}x{cf.get('height')}; rendering "
                 f"{a.width}x{a.height} as asked (--width/--height)")

    os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
    import vtkmodules
    import vtkmodules.vtkRenderingOpenGL2  # noqa: F401  (OpenGL render window factory)
    import vtkmodules.vtkRenderingVolumeOpenGL2  # noqa: F401  (GPU volume mapper factory)
    from vtkmodules.util.numpy_support import numpy_to_vtk
    from vtkmodules.vtkCommonDataModel import vtkImageData
    from vtkmodules.vtkIOImage import vtkPNGWriter
    from vtkmodules.vtkRenderingCore import (vtkRenderer, vtkRenderWindow, vtkVolume,
                                             vtkVolumeProperty, vtkWindowToImageFilter)
    from vtkmodules.vtkRenderingVolume import vtkGPUVolumeRayCastMapper

    # --- The volume: voxel centres at (i + ½)·s (SPEC §1); cell data gives SPEC's box too.
    img = vtkImageData()
    img.SetSpacing(*spacing)
    if a.geometry == "points":
        img.SetDimensions(*dims)
        img.SetOrigin(*[0.5 * s for s in spacing])
        data = img.GetPointData()
    else:
        img.SetDimensions(*[d + 1 for d in dims])
        img.SetOrigin(0.0, 0.0, 0.0)
        data = img.GetCellData()
    scal = numpy_to_vtk(np.ascontiguousarray(vol).ravel(), deep=1)
    scal.SetName("scalars")
    data.SetScalars(scal)

    # --- The 2D TF over VTK's axes, evaluated at texel centres in voxmix's coordinates.
    n = a.tf_size
    s = (np.arange(n) + 0.5) / n
    kappa = KAPPA[a.type]
    v_of_s = (s * (vmax - vmin) + vmin) / kappa
    value = (v_of_s - vr_m[0]) / (vr_m[1] - vr_m[0])
    mapper = vtkGPUVolumeRayCastMapper()
    if a.y_axis == "vtk-gradient":
        grad = s * 0.25 * (vmax - vmin) / kappa * (min_sp / avg_sp) / ((vr_m[1] - vr_m[0]) * gmax_m)
        y_top = float(grad[-1] + 0.5 / n * grad[-1] / s[-1])  # gradient' at t = 1
        if y_top < 1.0:
            note(f"VTK's gradient axis ends at gradient' = {y_top:.3f}: steeper voxels are "
                 "clamped to it (VTK normalizes |grad| by a quarter of the data range)")
    else:
        val_f, grad_f, info = feat.features(vol, spacing)
        del val_f
        # Re-normalize to the model's feature space if it differs from this volume's.
        g_model = grad_f * info["gradient_max"] * (vmax - vmin) / ((vr_m[1] - vr_m[0]) * gmax_m)
        g_arr = numpy_to_vtk(g_model.astype(np.float32).ravel(), deep=1)
        g_arr.SetName("gradient_feature")
        data.AddArray(g_arr)
        mapper.SetTransfer2DYAxisArray("gradient_feature")
        glo, ghi = float(g_model.min()), float(g_model.max())
        grad = glo + s * (ghi - glo)
        y_top = ghi
    dv, dg = abs(value[1] - value[0]), abs(grad[1] - grad[0])
    for j, (_, icov, _, _) in enumerate(etfs):
        cov = np.linalg.inv(icov)
        if math.sqrt(cov[0, 0]) < 2 * dv or math.sqrt(cov[1, 1]) < 2 * dg:
            note(f"ETF {j} (σ = {math.sqrt(cov[0, 0]):.2g}, {math.sqrt(cov[1, 1]):.2g}) is narrower "
                 f"than 2 TF texels ({dv:.2g}, {dg:.2g}); raise --tf-size")
    gv, vv = np.meshgrid(grad, value, indexing="ij")  # rows: t (y axis), columns: s
    rgba = etf_table(etfs, vv, gv, a.step).astype(np.float32)
    tf = vtkImageData()
    tf.SetDimensions(n, n, 1)
    tf_arr = numpy_to_vtk(rgba.reshape(-1, 4), deep=1)
    tf.GetPointData().SetScalars(tf_arr)

    prop = vtkVolumeProperty()
    prop.SetTransferFunctionMode(vtkVolumeProperty.TF_2D)
    prop.SetTransferFunction2D(tf)
    prop.SetInterpolationTypeToLinear()
    prop.ShadeOff()
    prop.SetScalarOpacityUnitDistance(min_sp)  # no effect on 2D TFs (see module doc)

    mapper.SetInputData(img)
    mapper.SetBlendModeToComposite()
    mapper.AutoAdjustSampleDistancesOff()
    mapper.LockSampleDistanceToInputSpacingOff()
    mapper.SetSampleDistance(a.step * min_sp)
    mapper.SetImageSampleDistance(1.0)
    mapper.SetUseJittering(0)

    volume = vtkVolume()
    volume.SetMapper(mapper)
    volume.SetProperty(prop)

    ren = vtkRenderer()
    ren.SetBackground(0.0, 0.0, 0.0)
    ren.AddVolume(volume)
    win = vtkRenderWindow()
    win.SetOffScreenRendering(1)
    win.SetMultiSamples(0)
    win.SetSize(a.width, a.height)
    win.AddRenderer(ren)

    vc = ren.GetActiveCamera()
    vc.SetPosition(*cam["position"])
    vc.SetFocalPoint(*cam["focal_point"])
    vc.SetViewUp(*cam["view_up"])
    if cam["projection"] == "orthographic":
        vc.ParallelProjectionOn()
        vc.SetParallelScale(float(cam["parallel_scale"]))
    else:
        vc.SetViewAngle(float(cam.get("view_angle_deg", 30.0)))
    ren.ResetCameraClippingRange()

    times = []
    for i in range(a.frames):
        t0 = time.perf_counter()
        win.Render()
        win.WaitForCompletion()
        dt = time.perf_counter() - t0
        if i == 0:
            warm = dt
        else:
            times.append(dt)

    caps = win.ReportCapabilities() or ""
    renderer = next((ln.split(":", 1)[1].strip() for ln in caps.splitlines()
                     if ln.startswith("OpenGL renderer string")), None)
    gl_version = next((ln.split(":", 1)[1].strip() for ln in caps.splitlines()
                       if ln.startswith("OpenGL version string")), None)

    out_path = None
    if a.out:
        w2i = vtkWindowToImageFilter()
        w2i.SetInput(win)
        w2i.SetInputBufferTypeToRGB()
        w2i.ReadFrontBufferOff()
        w2i.Update()
        tmp = a.out + ".tmp.png"
        wr = vtkPNGWriter()
        wr.SetFileName(tmp)
        wr.SetInputConnection(w2i.GetOutputPort())
        wr.Write()
        if wr.GetErrorCode() != 0 or not os.path.exists(tmp):
            fail(f"cannot write PNG {a.out}")
        os.replace(tmp, a.out)  # never a partial output file
        out_path = a.out

    spf = statistics.fmean(times)
    res = {
        "peer": "vtk",
        "version": vtkmodules.__version__,
        "renderer": renderer,
        "gl_version": gl_version,
        "window": win.GetClassName(),
        "width": a.width,
        "height": a.height,
        "step": a.step,
        "sample_distance": a.step * min_sp,
        "etfs": len(etfs),
        "y_axis": a.y_axis,
        "geometry": a.geometry,
        "gradient_axis_top": y_top,
        "tf_size": n,
        "frames": a.frames,
        "timed_frames": len(times),
        "warmup_seconds": warm,
        "seconds_per_frame": spf,
        "median_seconds_per_frame": statistics.median(times),
        "min_seconds_per_frame": min(times),
        "fps": 1.0 / spf,
        "timing": "Render()+WaitForCompletion(), mean over frames after the first",
        "lp_num_threads": os.environ.get("LP_NUM_THREADS"),
        "cpu_count": os.cpu_count(),
        "camera": cam,
        "out": out_path,
    }
    json.dump(res, sys.stdout)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
