"""One peer render job, run in its own process by bench/peers.py (inside the benchmark venv).

    python worker.py JOB.json

The job names the tool (`vtk` or `yt`), the raw volume (x fastest, little-endian), its spacing,
the TF control points, the camera, the image size, the thread count, the sampling setting and how
many frames to render. The worker loads the raw file into memory (as a user of the tool would),
renders the frames, writes the last one as an 8-bit RGB PNG, and prints one JSON line with its
timings. Peak memory is measured by the parent (wait4 on this process).

Every mapping from Voxcast's conventions (DESIGN.md section 2) to the tool is made here and
documented in the "Peers" section of docs/benchmarks.md.
"""

import json
import math
import os
import sys
import time

import numpy as np

DTYPES = {"u8": "<u1", "i8": "<i1", "u16": "<u2", "i16": "<i2", "u32": "<u4", "f32": "<f4"}


def tf_eval(points, x):
    """Piecewise-linear TF curve `points` [(key, value...)] at keys `x`, constant outside."""
    keys = np.array([p[0] for p in points])
    vals = np.array([p[1:] for p in points], dtype=np.float64)
    return np.stack([np.interp(x, keys, vals[:, i]) for i in range(vals.shape[1])], axis=-1)


def world_geometry(dims, spacing):
    """(extent E, max(E)) of DESIGN.md's world space: world = (index*spacing - E/2) / max(E)."""
    ext = np.array([(d - 1) * s for d, s in zip(dims, spacing)], dtype=np.float64)
    return ext, float(ext.max())


def orbit_eye(cam):
    """Eye position of DESIGN.md's orbit camera."""
    az, el = math.radians(cam["azimuth"]), math.radians(cam["elevation"])
    d = cam["distance"]
    return np.array([d * math.cos(el) * math.cos(az), d * math.cos(el) * math.sin(az), d * math.sin(el)])


def load_raw(job):
    """The volume as a 1-D array in file order (x fastest), read into memory."""
    w, h, d = job["dims"]
    a = np.fromfile(job["raw"], dtype=DTYPES[job["dtype"]], count=w * h * d)
    if a.size != w * h * d:
        raise SystemExit(f"{job['raw']}: {a.size} voxels, {w}x{h}x{d} needs {w * h * d}")
    return a


def save_png(path, rgb):
    from PIL import Image

    Image.fromarray(rgb, "RGB").save(path)


def to_rgb8(x):
    """DESIGN.md output: round(clamp(x, 0, 1) * 255), no gamma."""
    return np.round(np.clip(x, 0.0, 1.0) * 255.0).astype(np.uint8)


def run_vtk(job):
    import vtk
    from vtk.util import numpy_support

    threads = job["threads"]
    vtk.vtkMultiThreader.SetGlobalMaximumNumberOfThreads(threads)
    vtk.vtkSMPTools.Initialize(threads)

    t0 = time.perf_counter()
    flat = load_raw(job)
    dims, spacing = job["dims"], job["spacing"]
    ext, emax = world_geometry(dims, spacing)
    img = vtk.vtkImageData()
    img.SetDimensions(*dims)
    # World space of DESIGN.md: index * spacing / max(E), centred on the origin.
    img.SetSpacing(*[s / emax for s in spacing])
    img.SetOrigin(*(-ext / 2 / emax))
    arr = numpy_support.numpy_to_vtk(flat, deep=False)
    arr.SetName("v")
    img.GetPointData().SetScalars(arr)
    load_s = time.perf_counter() - t0

    # Step: `step` finest voxel edges, in world units.
    dt = job["step"] * min(spacing) / emax
    lo, hi = job["range"]
    keys = np.union1d(np.linspace(0.0, 1.0, 1025), [p[0] for p in job["tf"]["sigma"] + job["tf"]["colors"]])
    keys = keys[(keys >= 0) & (keys <= 1)]
    colors = tf_eval(job["tf"]["colors"], keys)
    sigma = tf_eval(job["tf"]["sigma"], keys)[:, 0]
    # The opacity unit distance: by default the step itself (see below); a job may set another
    # one to check VTK's own distance correction.
    unit = job.get("vtk_opacity_unit", dt)
    ctf = vtk.vtkColorTransferFunction()
    otf = vtk.vtkPiecewiseFunction()
    for k, c, s in zip(keys, colors, sigma):
        v = lo + k * (hi - lo)
        ctf.AddRGBPoint(v, *c)
        # VTK's opacity is per ScalarOpacityUnitDistance; with the unit distance equal to the
        # sample distance it is the opacity of one step, 1 - exp(-sigma dt), uncorrected.
        otf.AddPoint(v, 1.0 - math.exp(-s * unit))
    prop = vtk.vtkVolumeProperty()
    prop.SetColor(ctf)
    prop.SetScalarOpacity(otf)
    prop.SetScalarOpacityUnitDistance(unit)
    prop.SetInterpolationTypeToLinear()
    prop.ShadeOff()

    mapper = vtk.vtkFixedPointVolumeRayCastMapper()
    mapper.SetInputData(img)
    mapper.SetNumberOfThreads(threads)
    mapper.SetAutoAdjustSampleDistances(0)
    mapper.SetLockSampleDistanceToInputSpacing(0)
    mapper.SetSampleDistance(dt)
    mapper.SetImageSampleDistance(1.0)
    mapper.SetBlendModeToComposite()
    volume = vtk.vtkVolume()
    volume.SetMapper(mapper)
    volume.SetProperty(prop)

    ren = vtk.vtkRenderer()
    ren.SetBackground(0, 0, 0)
    ren.AddVolume(volume)
    win = vtk.vtkRenderWindow()
    win.SetOffScreenRendering(1)
    win.SetMultiSamples(0)
    win.AddRenderer(ren)
    w, h = job["size"]
    win.SetSize(w, h)
    cam = ren.GetActiveCamera()
    eye = orbit_eye(job["camera"])
    cam.SetFocalPoint(0, 0, 0)
    cam.SetPosition(*eye)
    cam.SetViewUp(0, 0, 1)
    cam.SetViewAngle(job["camera"]["fov"])
    ren.ResetCameraClippingRange()

    times = []
    for _ in range(job["frames"]):
        t = time.perf_counter()
        win.Render()
        times.append(time.perf_counter() - t)
    grab = vtk.vtkWindowToImageFilter()
    grab.SetInput(win)
    grab.SetInputBufferTypeToRGB()
    grab.ReadFrontBufferOff()
    grab.Update()
    out = grab.GetOutput()
    rgb = numpy_support.vtk_to_numpy(out.GetPointData().GetScalars()).reshape(h, w, 3)
    # VTK's image row 0 is the bottom; DESIGN.md's row 0 is the top.
    save_png(job["png"], np.ascontiguousarray(rgb[::-1]))
    return {"load_s": load_s, "frames_s": times, "sample_distance_world": dt}


def run_yt(job):
    import yt

    yt.set_log_level(40)
    t0 = time.perf_counter()
    flat = load_raw(job)
    w, h, d = job["dims"]
    spacing = job["spacing"]
    ext, emax = world_geometry(job["dims"], spacing)
    # yt indexes arrays [x, y, z] and stores cells; our voxels are points, so each voxel becomes
    # the cell centred on it: the domain reaches half a voxel past the first and last voxel.
    vol = flat.reshape(d, h, w).transpose(2, 1, 0).astype(np.float64)
    half = 0.5 * np.array(spacing) / emax
    bbox = np.stack([-ext / 2 / emax - half, ext / 2 / emax + half], axis=1)
    ds = yt.load_uniform_grid({"v": (vol, "")}, vol.shape, length_unit=1.0, bbox=bbox, nprocs=1)
    del vol
    load_s = time.perf_counter() - t0

    lens = job.get("yt_lens", "perspective")
    sc = yt.create_scene(ds, field="v", lens_type=lens)
    src = sc[0]
    src.set_log(False)
    src.num_samples = job["yt_samples"]
    src.num_threads = job["threads"]
    cam = sc.camera
    cam.resolution = tuple(job["size"])
    eye = orbit_eye(job["camera"])
    cam.focus = ds.arr([0.0, 0.0, 0.0], "code_length")
    cam.set_position(ds.arr(eye, "code_length"), north_vector=[0.0, 0.0, 1.0])
    n = job["size"][0]
    half_tan = math.tan(math.radians(job["camera"]["fov"]) / 2)
    if lens == "perspective":
        # yt's perspective lens puts its outermost rays through the image edges' pixel centres at
        # +-width/2 on a plane width[2] ahead: so width[0]/width[2] = 2 (1 - 1/N) tan(fov/2) gives
        # DESIGN.md's pixel-centre rays exactly (the spacing between rays is 2 tan(fov/2) / N).
        depth = 1.0
        wide = 2.0 * (1.0 - 1.0 / n) * half_tan * depth
        cam.width = ds.arr([wide, wide * job["size"][1] / n, depth], "code_length")
        # A ray's parameter t in [0, 1] spans max_length * |dir| world units, |dir| >= 1.
        t_length = float(np.linalg.norm(eye) + 0.5 * np.linalg.norm(np.asarray(ds.domain_width)))
    else:
        # Plane-parallel, against Voxcast's --orthographic: the view's height at the target is
        # 2 distance tan(fov/2); rays run through a slab 2 world units deep (t in [0, 1]).
        wide = 2.0 * job["camera"]["distance"] * half_tan
        cam.width = ds.arr([wide, wide * job["size"][1] / n, 2.0], "code_length")
        t_length = 2.0

    # Emission-absorption, per yt's FIT_eval_transfer with grey_opacity: each sample does
    # rgba = dt*(c*alpha) + (1 - dt*alpha)*rgba, dt in ray-parameter units, so alpha = sigma *
    # t_length (perspective: exact for the central ray; sigma too small by up to
    # sqrt(1 + u^2 + v^2), 9 % at the corners).
    lo, hi = job["range"]
    pad = (hi - lo) * 1e-3
    tf = yt.ColorTransferFunction((lo - pad, hi + pad), nbins=4096, grey_opacity=True)
    keys = (tf.alpha.x - lo) / (hi - lo)
    colors = tf_eval(job["tf"]["colors"], keys)
    sigma = tf_eval(job["tf"]["sigma"], keys)[:, 0]
    for i, f in enumerate((tf.red, tf.green, tf.blue)):
        f.y[:] = colors[:, i]
    tf.alpha.y[:] = sigma * t_length
    src.set_transfer_function(tf)

    times = []
    for _ in range(job["frames"]):
        t = time.perf_counter()
        im = np.asarray(sc.render())
        times.append(time.perf_counter() - t)
    # yt's image is indexed [x, y] with x along the camera's east and y along north reversed
    # (found once by matching an asymmetric scene); a transpose gives DESIGN.md's [row, column].
    rgb = to_rgb8(np.transpose(im[:, :, :3], (1, 0, 2)))
    save_png(job["png"], np.ascontiguousarray(rgb))
    return {"load_s": load_s, "frames_s": times, "alpha_scale": t_length, "lens": lens}


def main():
    with open(sys.argv[1]) as f:
        job = json.load(f)
    os.environ.setdefault("OMP_NUM_THREADS", str(job["threads"]))
    try:
        res = {"vtk": run_vtk, "yt": run_yt}[job["tool"]](job)
    except MemoryError as e:
        print(json.dumps({"error": f"MemoryError: {e}"}), flush=True)
        sys.exit(3)
    print(json.dumps(res), flush=True)


if __name__ == "__main__":
    main()
