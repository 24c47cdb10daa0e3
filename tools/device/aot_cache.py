"""Build, on a machine without a GPU, Warp's CUDA kernel cache for the runs of tools/device.

Warp compiles a module when it is first launched; on a fresh GPU machine the MuJoCo Warp pipeline
of siglona takes minutes of compiling before the first step. Warp's NVRTC works without a GPU, so
this script runs the locomotion and SigLoMa envs on Warp's CPU device (which creates every
kernel the step path uses), then compiles each module that ran for CUDA: as sm_90 CUBIN and as
PTX for Warp's default PTX arch (which of the two a GPU loads depends on its driver). The CUDA
artifacts go into one tarball; unpacked into WARP_CACHE_PATH on the GPU machine, the modules load
without compiling. Kernels that only a CUDA code path creates still compile there.

    python tools/device/aot_cache.py --out .gpu/aot/warpcache.tar.xz

Warp keys its cache by its own version and by each module's source, so the cache is of use there
only if this machine runs the warp-lang, mujoco-warp and mujoco that ``.gpu/p4`` stages for the GPU. The
script refuses to build it otherwise; ``bash tools/device/aot_env.sh`` makes a venv with the staged
versions (``/tmp/aotenv``), and ``/tmp/aotenv/bin/python tools/device/aot_cache.py`` builds it.
"""

from __future__ import annotations

import argparse
import os
import re
import tarfile
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _envs(controller: str):
    from hydra import compose, initialize_config_dir

    from siglona.runner import make_env

    common = ["device=cpu", "env.num_envs=4"]
    with initialize_config_dir(str(ROOT / "conf"), version_base=None):
        yield make_env(compose("config", ["task=locomotion", *common]), "cpu")
        # env.masked_reset / env.warp_perception: their view and Sigma Point kernels are Warp modules of their own
        yield make_env(compose("config", ["+experiment=siglona", f"task.controller={controller}",
                                          "env.masked_reset=true", "env.warp_perception=true", *common]), "cpu")


def staged_versions(p4: Path) -> dict[str, str]:
    """The warp-lang, mujoco-warp and mujoco versions of the wheels staged in ``p4`` (``.gpu/p4``)."""
    from packaging.utils import parse_wheel_filename

    names = [w.name for w in (p4 / "wheels").glob("*.whl")]
    if (p4 / "warp.name").is_file():  # warp's wheel travels in pieces; this file names it
        names.append((p4 / "warp.name").read_text().strip())
    wanted = {"warp-lang", "mujoco-warp", "mujoco"}
    return {str(n): str(v) for n, v, *_ in map(parse_wheel_filename, names) if n in wanted}


def check_versions(p4: Path) -> None:
    """Stop, naming both versions, if this machine's warp-lang, mujoco-warp or mujoco is not the staged one."""
    from importlib.metadata import version

    staged = staged_versions(p4)
    if not staged:
        raise SystemExit(f"{p4}: no staged warp or mujoco-warp wheel; run ../shared/gpu/stage-wheels.sh first "
                         "(or pass --staged '' to build for this machine's versions)")
    wrong = [f"{pkg} {version(pkg)} here, {v} staged" for pkg, v in staged.items() if version(pkg) != v]
    if wrong:
        raise SystemExit("the kernel cache would not match the GPU machine's packages (" + "; ".join(wrong)
                         + "): run `bash tools/device/aot_env.sh` and build with /tmp/aotenv/bin/python")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(ROOT / ".gpu/aot/warpcache.tar.xz"))
    ap.add_argument("--controller", default="default")
    ap.add_argument("--arch", type=int, default=90)
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--staged", default=str(ROOT / ".gpu/p4"),
                    help="the staged wheels whose versions the cache must match ('' to skip the check)")
    ap.add_argument("--print-staged", action="store_true",
                    help="print the staged versions as pip requirements and stop (for aot_env.sh)")
    args = ap.parse_args()
    if args.print_staged:
        print(" ".join(f"{k}=={v}" for k, v in sorted(staged_versions(Path(args.staged)).items())))
        return
    if args.staged:
        check_versions(Path(args.staged))

    import warp as wp

    cache = Path(tempfile.mkdtemp(prefix="siglona_warpcache_"))
    wp.config.kernel_cache_dir = str(cache)
    wp.config.quiet = True
    wp.init()
    from warp._src import context

    t0 = time.time()
    for env in _envs(args.controller):
        td = env.reset()
        for _ in range(3):
            td = env.rand_step(td)
        env.close()
    mods = [m for m in context.user_modules.values() if m.execs]
    print(f"{len(mods)} modules ran on the CPU device ({time.time() - t0:.0f} s)")

    ptx_arch = min(args.arch, context.runtime.default_ptx_arch)
    jobs = [(m, False, args.arch) for m in mods] + [(m, True, ptx_arch) for m in mods]
    failed = []

    def build(job):
        mod, use_ptx, arch = job
        try:
            wp.compile_aot_module(mod, arch=arch, use_ptx=use_ptx)
        except Exception as err:  # noqa: BLE001 - reported below; the GPU then compiles it
            failed.append(f"{mod.name} ({'ptx' if use_ptx else 'cubin'}): {err}")

    t0 = time.time()
    with ThreadPoolExecutor(max_workers=args.workers) as pool:
        list(pool.map(build, jobs))
    print(f"compiled {len(jobs) - len(failed)} of {len(jobs)} CUDA artifacts in {time.time() - t0:.0f} s")
    for line in failed:
        print("  failed:", line)

    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    version_dir = Path(wp.config.kernel_cache_dir)
    keep = (".cubin", ".ptx", ".meta")
    with tarfile.open(out, "w:xz") as tar:
        for path in sorted(version_dir.rglob("*")):
            # skip Warp's per-process build folders (<module>_p<pid>_t<thread>) left by a failure
            if path.is_file() and path.suffix in keep and not re.search(r"_p\d+_t\d+$", path.parent.name):
                tar.add(path, arcname=str(path.relative_to(version_dir.parent)))
    print(f"wrote {out} ({out.stat().st_size / 2**20:.1f} MiB); unpack into WARP_CACHE_PATH")


if __name__ == "__main__":
    main()
