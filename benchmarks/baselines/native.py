"""Non-JAX baselines for `benchmarks/benchmark.py`: the same cloth step in plain C (built at
run time with the system's C compiler) and in NVIDIA Warp's CPU kernels (when `warp-lang` is
installed: `pip install -e ".[bench]"`). Each returns `run(x, v, steps) -> (x, v)` on numpy
float32 arrays, or None when its tool is missing."""

import ctypes
import pathlib
import shutil
import subprocess
import tempfile

import numpy as np

_HERE = pathlib.Path(__file__).parent


def c_rollout(pairs, rest, m, inv_m, *, dt, ks, kd, drag, kg, ground, g):
    """The cloth in single-threaded C, `cc -O3`; None without a C compiler."""
    cc = shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
    if cc is None:
        return None
    lib_path = pathlib.Path(tempfile.mkdtemp()) / "cloth.so"
    subprocess.run([cc, "-O3", "-shared", "-fPIC", str(_HERE / "cloth.c"), "-o", str(lib_path), "-lm"], check=True)
    lib = ctypes.CDLL(str(lib_path))
    f32p, i32p = ctypes.POINTER(ctypes.c_float), ctypes.POINTER(ctypes.c_int)
    lib.cloth_run.argtypes = [ctypes.c_int, ctypes.c_int, i32p, f32p, f32p, f32p, f32p, f32p, f32p, ctypes.c_int] + [ctypes.c_float] * 7
    pairs = np.ascontiguousarray(pairs, np.int32)
    rest, m, inv_m = (np.ascontiguousarray(a, np.float32) for a in (rest, m, inv_m))
    ptr = lambda a, t: a.ctypes.data_as(t)

    def run(x, v, steps):
        x, v = np.array(x, np.float32, order="C"), np.array(v, np.float32, order="C")
        f = np.empty_like(x)
        lib.cloth_run(len(x), len(pairs), ptr(pairs, i32p), ptr(rest, f32p), ptr(x, f32p), ptr(v, f32p), ptr(m, f32p), ptr(inv_m, f32p), ptr(f, f32p), steps, dt, ks, kd, drag, kg, ground, g)
        return x, v

    return run


def warp_rollout(pairs, rest, m, inv_m, *, dt, ks, kd, drag, kg, ground, g):
    """The cloth as NVIDIA Warp CPU kernels (a spring kernel with atomic adds, then an
    integration kernel, as Warp's own cloth examples do); None without `warp-lang`."""
    try:
        import warp as wp
    except ImportError:
        return None
    wp.config.quiet = True
    wp.init()

    @wp.kernel
    def springs_kernel(x: wp.array(dtype=wp.vec3), v: wp.array(dtype=wp.vec3), pairs: wp.array(dtype=wp.int32, ndim=2),
                       rest: wp.array(dtype=float), ks: float, kd: float, f: wp.array(dtype=wp.vec3)):
        s = wp.tid()
        i, j = pairs[s, 0], pairs[s, 1]
        l = x[i] - x[j]
        length = wp.length(l)
        u = l / wp.max(length, 1e-12)
        c = -(ks * (length - rest[s]) + kd * wp.dot(v[i] - v[j], u))
        wp.atomic_add(f, i, c * u)
        wp.atomic_sub(f, j, c * u)

    @wp.kernel
    def integrate_kernel(x: wp.array(dtype=wp.vec3), v: wp.array(dtype=wp.vec3), f: wp.array(dtype=wp.vec3),
                         m: wp.array(dtype=float), inv_m: wp.array(dtype=float), dt: float, drag: float,
                         kg: float, ground: float, g: float):
        p = wp.tid()
        depth = ground - x[p][2]
        total = f[p] - drag * v[p] + wp.vec3(0.0, 0.0, -g * m[p] + kg * wp.max(depth, 0.0))
        vn = v[p] + dt * total * inv_m[p]
        v[p] = vn
        x[p] = x[p] + dt * vn
        f[p] = wp.vec3(0.0, 0.0, 0.0)

    arr = lambda a, dtype=float: wp.array(np.ascontiguousarray(a), dtype=dtype, device="cpu")
    pairs_w, rest_w, m_w, inv_m_w = arr(np.asarray(pairs, np.int32), wp.int32), arr(np.asarray(rest, np.float32)), arr(np.asarray(m, np.float32)), arr(np.asarray(inv_m, np.float32))

    def run(x, v, steps):
        xw, vw = arr(np.asarray(x, np.float32), wp.vec3), arr(np.asarray(v, np.float32), wp.vec3)
        fw = wp.zeros(len(x), dtype=wp.vec3, device="cpu")
        for _ in range(steps):
            wp.launch(springs_kernel, dim=len(pairs_w), inputs=[xw, vw, pairs_w, rest_w, ks, kd, fw], device="cpu")
            wp.launch(integrate_kernel, dim=len(xw), inputs=[xw, vw, fw, m_w, inv_m_w, dt, drag, kg, ground, g], device="cpu")
        wp.synchronize_device("cpu")
        return xw.numpy(), vw.numpy()

    return run
