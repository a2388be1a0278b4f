"""rsadapt's PyTorch ports of Sheng029's Keras networks against the authors' own TensorFlow code.

DSMNet (their ``FullNet``), StereoNet and DenseMapNet of github Sheng029/StereoMatchingRemoteSensing,
each with its released US3D weights (``../shared/weights/us3d``), on the same real 1024² US3D tile
(JAX_072_011_022 of ``../shared/data/us3d-jax``, ``x / 127.5 − 1`` per band as their reader does).
TensorFlow never enters rsadapt's venv: per model, this script starts two persistent workers — itself
with ``--worker tf`` under the TensorFlow venv's python (``--tf-python``, default ``.venv-tf/bin/python``;
``make bench-tf`` creates it) and ``--worker torch`` under this python. The TF worker builds the
authors' model from THEIR code (``--authors-code DIR``, a checkout of the repository that you clone;
it is third-party code and is never copied into rsadapt) at the tile's size, loads their ``.h5`` with
``load_weights`` and calls ``model([left, right], training=False)`` inside a ``tf.function`` (graph
mode, what ``model.predict`` runs, without its per-call data pipeline, which on a 2-core machine left
the CPU idle for seconds in some calls; ``--tf-call predict`` or eager ``call`` to compare); the torch
worker builds ``rsadapt.create_model(name)`` and loads the same ``.h5`` with
``rsadapt.nn.keras.keras_state_dict``.

The parent sends ``run`` over each worker's stdin, alternately (tf, torch, tf, torch, …) after one
warm-up each, so machine load affects both alike; a worker answers one JSON line. Only the forward call
is timed (not the build). Reported: the median wall time, the peak memory of the forward (the worker's
``VmHWM`` over all its runs minus its ``VmRSS`` after building and loading weights, from
``/proc/self/status``; tracemalloc cannot see TensorFlow's allocations) and the difference of the two
frameworks' full-resolution predictions (mean / p99 / max |Δ| in px); also the ratio of the median CPU
seconds (``process_time``, summed over threads: steadier on a loaded machine, though TensorFlow's
pool threads spin a little while they wait), and how many cores other processes kept busy during the
timed runs (``/proc/stat``): on a shared machine, read the wall times with that figure. ``--threads`` (default 2) sets
``torch.set_num_threads`` and TensorFlow's intra-op pool; TensorFlow's inter-op pool is ``--tf-inter``
(default 1, so neither side runs more than ``--threads`` compute threads at a time).

``--check-golden`` first runs the authors' TF model at 512² on the crop stored in
``../shared/reference/golden_<model>.safetensors`` and prints how far each output is from it: proof
that the TF side is the real thing. ``--profile N`` prints, for rsadapt, the wall time of each top-level
submodule in one forward and the top N ops (self CPU time) of another under ``torch.profiler``.

    git clone https://github.com/Sheng029/StereoMatchingRemoteSensing ../StereoMatchingRemoteSensing
    make bench-tf AUTHORS_CODE=../StereoMatchingRemoteSensing
    .venv/bin/python benchmarks/bench_keras.py --authors-code ../StereoMatchingRemoteSensing \\
        --models dsmnet stereonet densemapnet --runs 3 --threads 2 --check-golden
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"
WEIGHTS = SHARED / "weights" / "us3d"
REFERENCE = SHARED / "reference"
TILE = "JAX_072_011_022"
DATA = SHARED / "data" / "us3d-jax"

# model → (display name, the authors' folder(s) to put on sys.path, module, class, .h5, golden outputs)
MODELS = {
    "dsmnet": dict(title="DSMNet", paths=("DSMNet", "DSMNet/FullNet"), module="fullnet", cls="FullModel",
                   weights=WEIGHTS / "DSMNet" / "FullNet" / "FullModel.h5",
                   golden=("out_low", "out_high", "out_refined")),
    "stereonet": dict(title="StereoNet", paths=("StereoNet",), module="stereonet", cls="StereoNet",
                      weights=WEIGHTS / "StereoNet" / "StereoNet.h5",
                      golden=("out_d0", "out_d1", "out_d2", "out_d3")),
    "densemapnet": dict(title="DenseMapNet", paths=("DenseMapNet",), module="densemapnet", cls="DenseMapNet",
                        weights=WEIGHTS / "DenseMapNet" / "DenseMapNet.h5", golden=("out_disparity",)),
}
MAX_DISP = 64  # their US3D models; rsadapt's equivalent is disp_range=(-64, 64)


def proc_status_mb(field: str) -> float:
    """``VmRSS`` / ``VmHWM`` of this process in MiB (Linux)."""
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024.0
    raise RuntimeError(f"no {field} in /proc/self/status")


def reset_hwm() -> bool:
    """Reset VmHWM to the current RSS (Linux ≥ 4.0); False where that is not allowed."""
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
        return True
    except OSError:
        return False


def normalised(raw: np.ndarray) -> np.ndarray:
    """uint8 H×W×C → float32 ``x / 127.5 − 1`` (the authors' ``read_tif``)."""
    return raw.astype(np.float32) / 127.5 - 1.0


# --------------------------------------------------------------------------------------------- workers
class TFRunner:
    """The authors' Keras model, from their code, with their weights."""

    def __init__(self, args, size: int):
        os.environ.setdefault("TF_USE_LEGACY_KERAS", "1")  # tf.keras = tf-keras 2.x, as their TF 2.5 code
        import tensorflow as tf

        tf.config.threading.set_intra_op_parallelism_threads(args.threads)
        tf.config.threading.set_inter_op_parallelism_threads(args.tf_inter)
        self.tf = tf
        spec = MODELS[args.model]
        code = Path(args.authors_code).resolve()
        for folder in (str(code),) + tuple(str(code / p) for p in spec["paths"]):
            if folder not in sys.path:
                sys.path.insert(0, folder)
        self._stub_unused_imports()
        import importlib

        module = importlib.import_module(spec["module"])
        net = getattr(module, spec["cls"])(height=size, width=size, channel=3, max_disp=MAX_DISP)
        net.build_model()  # prints their model.summary() (to stderr: stdout is the protocol)
        net.model.load_weights(str(spec["weights"]))
        self.model = net.model
        self.call = args.tf_call
        if self.call == "function":
            self.fn = tf.function(lambda a, b: self.model([a, b], training=False))
        self.info = dict(tf=tf.__version__, keras=self._tf_keras_version(),
                         onednn=os.environ.get("TF_ENABLE_ONEDNN_OPTS", "default"),
                         threads=f"intra {tf.config.threading.get_intra_op_parallelism_threads()}, "
                                 f"inter {tf.config.threading.get_inter_op_parallelism_threads()}")

    @staticmethod
    def _tf_keras_version() -> str:
        try:
            import tf_keras

            return f"tf-keras {tf_keras.__version__}"
        except ImportError:
            import tensorflow as tf

            return f"Keras {getattr(tf.keras, '__version__', '?')}"

    @staticmethod
    def _stub_unused_imports() -> None:
        """Their scripts import modules only their file I/O uses (PIL, GDAL via utils.data_loader, and
        StereoNet a ``Utils.data_loader`` that exists only as ``utils/`` on a case-sensitive disk). Where
        one is missing, a stand-in module is registered; nothing of the model needs them."""
        import types

        def stub(name: str, **attrs):
            mod = types.ModuleType(name)
            mod.__dict__.update(attrs)
            sys.modules[name] = mod
            return mod

        try:
            import PIL.Image  # noqa: F401
        except ImportError:
            stub("PIL", Image=stub("PIL.Image"))
        try:
            from osgeo import gdal  # noqa: F401
        except ImportError:
            stub("osgeo", gdal=stub("osgeo.gdal"))
        try:
            import Utils.data_loader  # noqa: F401
        except ImportError:
            import utils.data_loader as loader

            stub("Utils", data_loader=loader)
            sys.modules["Utils.data_loader"] = loader

    def __call__(self, left: np.ndarray, right: np.ndarray) -> list[np.ndarray]:
        """NHWC float32 → every output as N×H×W float32, in their order."""
        if self.call == "predict":
            outs = self.model.predict([left, right], verbose=0)
        elif self.call == "call":
            outs = self.model([left, right], training=False)
        else:
            outs = self.fn(self.tf.constant(left), self.tf.constant(right))
        outs = outs if isinstance(outs, (list, tuple)) else [outs]
        return [np.asarray(o)[..., 0] for o in outs]

    @staticmethod
    def inputs(left: np.ndarray, right: np.ndarray):
        return normalised(left)[None], normalised(right)[None]


class TorchRunner:
    """rsadapt's port, with the authors' .h5 converted by keras_state_dict."""

    def __init__(self, args, size: int):
        import torch

        import rsadapt
        from rsadapt.nn.keras import keras_state_dict

        torch.set_num_threads(args.threads)
        self.torch = torch
        net = rsadapt.create_model(args.model, disp_range=(-MAX_DISP, MAX_DISP)).eval()
        net.load_state_dict(keras_state_dict(net, MODELS[args.model]["weights"]), strict=True)
        self.model = net
        self.info = dict(torch=torch.__version__, threads=str(torch.get_num_threads()))

    def __call__(self, left, right) -> list[np.ndarray]:
        with self.torch.inference_mode():
            out = self.model(left, right)
        return [out.disparity[:, 0].numpy()]

    def inputs(self, left: np.ndarray, right: np.ndarray):
        return tuple(self.torch.from_numpy(normalised(x).transpose(2, 0, 1).copy())[None] for x in (left, right))

    def profile(self, left, right, top: int) -> str:
        """Wall seconds per top-level submodule of one forward (forward hooks; the rest is the network's
        own code: volumes, resizes, padding), then the top ops of another under torch.profiler."""
        from torch.profiler import ProfilerActivity, profile

        stages: dict[str, float] = {}
        hooks = []
        children = []
        for name, child in self.model.named_children():  # a ModuleList is never called: its items are
            if isinstance(child, (self.torch.nn.ModuleList, self.torch.nn.ModuleDict)):
                children += [(f"{name}.{sub}", item) for sub, item in child.named_children()]
            else:
                children.append((name, child))
        for name, child in children:
            def pre(_m, _inp, name=name):
                stages[name + "@"] = time.perf_counter()

            def post(_m, _inp, _out, name=name):
                stages[name] = stages.get(name, 0.0) + time.perf_counter() - stages.pop(name + "@")

            hooks += [child.register_forward_pre_hook(pre), child.register_forward_hook(post)]
        try:
            start = time.perf_counter()
            with self.torch.inference_mode():
                self.model(left, right)
            total = time.perf_counter() - start
        finally:
            for h in hooks:
                h.remove()
        rest = total - sum(stages.values())
        lines = [f"by submodule (one forward, {total:.2f} s wall): "
                 + ", ".join(f"{k} {v:.2f} s" for k, v in stages.items()) + f", rest {rest:.2f} s"]
        with self.torch.inference_mode(), profile(activities=[ProfilerActivity.CPU]) as prof:
            self.model(left, right)
        lines.append(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=top))
        return "\n".join(lines)


def worker(args) -> int:
    """One persistent worker: answers one JSON line per command read from stdin."""
    proto = os.fdopen(os.dup(1), "w", buffering=1)
    os.dup2(2, 1)  # everything else printed (their model.summary(), TF's logs) goes to stderr
    sys.stdout = sys.stderr

    def reply(**kw):
        proto.write(json.dumps(kw) + "\n")

    try:
        left, right = np.load(args.left), np.load(args.right)
        size = left.shape[0]
        start = time.perf_counter()
        runner = (TFRunner if args.worker == "tf" else TorchRunner)(args, size)
        x = runner.inputs(left, right)
        baseline = proc_status_mb("VmRSS")
        reply(ready=True, build_s=time.perf_counter() - start, rss_mb=baseline, **runner.info)
        peak = 0.0
        for line in sys.stdin:
            cmd = line.split()
            if not cmd or cmd[0] == "quit":
                break
            if cmd[0] == "run":
                resettable = reset_hwm()
                before = proc_status_mb("VmRSS")
                t0, c0 = time.perf_counter(), time.process_time()
                outs = runner(*x)
                seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
                hwm = proc_status_mb("VmHWM")
                peak = max(peak, hwm - baseline)
                np.save(cmd[1], np.stack(outs).astype(np.float32))
                reply(seconds=seconds, cpu_s=cpu, peak_mb=peak, run_peak_mb=(hwm - before) if resettable else None)
            elif cmd[0] == "profile":
                reply(table=runner.profile(*x, int(cmd[1])))
        return 0
    except Exception as exc:  # noqa: BLE001 - reported to the parent in one line
        import traceback

        traceback.print_exc()
        reply(error=f"{type(exc).__name__}: {str(exc).strip().splitlines()[0] if str(exc).strip() else ''}")
        return 1


# ---------------------------------------------------------------------------------------------- parent
class Worker:
    def __init__(self, python: str, kind: str, args, left: Path, right: Path, log: Path):
        env = dict(os.environ, TF_USE_LEGACY_KERAS="1", TF_CPP_MIN_LOG_LEVEL="2",
                   OMP_NUM_THREADS=str(args.threads), MKL_NUM_THREADS=str(args.threads))
        cmd = [python, str(Path(__file__).resolve()), "--worker", kind, "--model", args.model,
               "--authors-code", str(args.authors_code), "--threads", str(args.threads),
               "--tf-inter", str(args.tf_inter), "--tf-call", args.tf_call, "--left", str(left), "--right", str(right)]
        self.kind, self.log = kind, log
        self.logfh = open(log, "w")
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self.logfh, text=True,
                                     env=env, cwd=str(ROOT))
        self.info = self.answer()

    def answer(self) -> dict:
        line = self.proc.stdout.readline()
        if not line:
            raise SystemExit(f"bench_keras: the {self.kind} worker exited (rc {self.proc.wait()}); "
                             f"its log: {self.log}\n" + self.tail())
        got = json.loads(line)
        if "error" in got:
            raise SystemExit(f"bench_keras: {self.kind} worker: {got['error']} (log: {self.log})\n" + self.tail())
        return got

    def tail(self, n: int = 15) -> str:
        self.logfh.flush()
        return "".join(Path(self.log).read_text(errors="replace").splitlines(True)[-n:])

    def send(self, *cmd) -> dict:
        self.proc.stdin.write(" ".join(map(str, cmd)) + "\n")
        self.proc.stdin.flush()
        return self.answer()

    def close(self) -> None:
        try:
            self.proc.stdin.write("quit\n")
            self.proc.stdin.close()
        except OSError:
            pass
        self.proc.wait(timeout=60)
        self.logfh.close()


def check_setup(args) -> str | None:
    """The first missing piece, as one line, or None."""
    code = Path(args.authors_code) if args.authors_code else None
    if code is None or not code.is_dir():
        return (f"bench_keras: the authors' code is missing (--authors-code {args.authors_code}): "
                "git clone https://github.com/Sheng029/StereoMatchingRemoteSensing and pass its folder")
    for name in args.models:
        spec = MODELS[name]
        script = code / spec["paths"][-1] / f"{spec['module']}.py"
        if not script.is_file():
            return (f"bench_keras: {script} not found: --authors-code must be a checkout of "
                    "Sheng029/StereoMatchingRemoteSensing")
        if not spec["weights"].is_file():
            return f"bench_keras: the released weights {spec['weights']} are missing"
    if not Path(args.tf_python).is_file():
        return (f"bench_keras: no TensorFlow python at {args.tf_python} (make bench-tf creates .venv-tf, "
                "or pass --tf-python)")
    return None


def busy_cpu_s() -> float:
    """CPU seconds the whole machine has spent busy since boot (``/proc/stat``), all cores."""
    with open("/proc/stat") as fh:
        fields = [int(v) for v in fh.readline().split()[1:]]
    idle = fields[3] + (fields[4] if len(fields) > 4 else 0)  # idle + iowait
    return (sum(fields[:8]) - idle) / os.sysconf("SC_CLK_TCK")


def diff_stats(a: np.ndarray, b: np.ndarray) -> tuple[float, float, float]:
    d = np.abs(a.astype(np.float64) - b.astype(np.float64))
    return float(d.mean()), float(np.percentile(d, 99)), float(d.max())


def check_golden(args, name: str, tmp: Path) -> str:
    from safetensors.numpy import load_file

    path = REFERENCE / f"golden_{name}.safetensors"
    if not path.is_file():
        return f"golden ({MODELS[name]['title']}): {path} not found, skipped"
    data = load_file(str(path))
    args.model = name
    left, right = (tmp / f"golden_{k}.npy" for k in ("left", "right"))
    np.save(left, data["left_raw"][0].transpose(1, 2, 0))
    np.save(right, data["right_raw"][0].transpose(1, 2, 0))
    w = Worker(args.tf_python, "tf", args, left, right, tmp / f"golden_{name}_tf.log")
    try:
        out = tmp / f"golden_{name}_tf.npy"
        w.send("run", out)
    finally:
        w.close()
    got = np.load(out)
    size = data["left_raw"].shape[-1]
    parts = []
    for i, key in enumerate(MODELS[name]["golden"]):
        mean, _, mx = diff_stats(got[i], data[key][0, 0])
        parts.append(f"{key[4:]} {mean:.1e}/{mx:.1e}")
    return (f"golden ({MODELS[name]['title']}, authors' TF at {size}², mean/max |Δ| px vs "
            f"{path.name}): " + ", ".join(parts))


def bench(args, name: str, left: Path, right: Path, tmp: Path) -> dict:
    title = MODELS[name]["title"]
    args.model = name
    tf_w = Worker(args.tf_python, "tf", args, left, right, tmp / f"{name}_tf.log")
    torch_w = Worker(sys.executable, "torch", args, left, right, tmp / f"{name}_torch.log")
    times, cpus = {"tf": [], "torch": []}, {"tf": [], "torch": []}
    peaks, run_peaks, others = {}, {"tf": [], "torch": []}, []
    outs = {k: tmp / f"{name}_{k}.npy" for k in times}
    try:
        for i in range(args.runs + 1):  # run 0: warm-up (graph building, caches), not timed
            for kind, w in (("tf", tf_w), ("torch", torch_w)):
                busy, t0 = busy_cpu_s(), time.perf_counter()
                got = w.send("run", outs[kind])
                # cores kept busy by other processes meanwhile (the worker's own CPU time subtracted)
                others.append((busy_cpu_s() - busy - got["cpu_s"]) / (time.perf_counter() - t0))
                peaks[kind] = got["peak_mb"]
                if i:
                    times[kind].append(got["seconds"])
                    cpus[kind].append(got["cpu_s"])
                    if got["run_peak_mb"] is not None:
                        run_peaks[kind].append(got["run_peak_mb"])
                else:
                    print(f"  {title} {kind}: warm-up {got['seconds']:.2f} s", flush=True)
        table = torch_w.send("profile", args.profile)["table"] if args.profile else None
    finally:
        tf_w.close()
        torch_w.close()
    tf_out, torch_out = np.load(outs["tf"])[-1], np.load(outs["torch"])[-1]  # the prediction: last output
    mean, p99, mx = diff_stats(tf_out, torch_out)
    t_tf, t_torch = float(np.median(times["tf"])), float(np.median(times["torch"]))
    c_tf, c_torch = float(np.median(cpus["tf"])), float(np.median(cpus["torch"]))
    return dict(model=title, tf_s=t_tf, torch_s=t_torch, speedup=t_tf / t_torch, tf_mb=peaks["tf"],
                tf_cpu=c_tf, torch_cpu=c_torch, cpu_speedup=c_tf / c_torch, cpus=cpus,
                others=float(np.median(others[2:])) if len(others) > 2 else float("nan"),
                torch_mb=peaks["torch"], mean=mean, p99=p99, max=mx, times=times, run_peaks=run_peaks,
                tf_info=tf_w.info, torch_info=torch_w.info, profile=table)


def write_readme(rows, args, size, info_tf, info_torch) -> None:
    """The table between ``<!-- bench_keras:start/end -->`` in README.md (the markers must be there)."""
    readme = ROOT / "README.md"
    text = readme.read_text()
    start_mark, end_mark = "<!-- bench_keras:start -->", "<!-- bench_keras:end -->"
    if start_mark not in text or end_mark not in text:
        sys.exit(f"bench_keras: README.md has no {start_mark} … {end_mark} markers")
    others = max(r["others"] for r in rows)
    lines = [start_mark, "",
             f"`python benchmarks/bench_keras.py --authors-code DIR --models {' '.join(args.models)} --runs {args.runs} "
             f"--threads {args.threads} --readme` (`make bench-tf`): the authors' TensorFlow code and weights "
             f"against rsadapt's ports of them, on the {size[0]}×{size[1]} tile {TILE}, {args.threads} threads, "
             f"{args.runs} interleaved runs after a warm-up (median), TF {info_tf['tf']} ({args.tf_call}), "
             f"torch {info_torch['torch']}; other processes kept ≤ {others:.1f} of {os.cpu_count()} cores busy:", "",
             "| model | TF s | rsadapt s | speed-up (wall) | speed-up (CPU s) | TF peak MB | rsadapt peak MB "
             r"| mean \|Δ\| px | max \|Δ\| px |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['model']} | {r['tf_s']:.2f} | {r['torch_s']:.2f} | {r['speedup']:.2f}× | "
                     f"{r['cpu_speedup']:.2f}× | {r['tf_mb']:.0f} | {r['torch_mb']:.0f} | {r['mean']:.1e} | {r['max']:.1e} |")
    lines += ["", end_mark]
    start, end = text.index(start_mark), text.index(end_mark) + len(end_mark)
    readme.write_text(text[:start] + "\n".join(lines) + text[end:])
    print(f"bench_keras: wrote the table into {readme}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--authors-code", help="a checkout of github Sheng029/StereoMatchingRemoteSensing")
    parser.add_argument("--models", nargs="+", choices=list(MODELS), default=list(MODELS))
    parser.add_argument("--runs", type=int, default=3, help="timed runs per framework (after one warm-up)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--tf-inter", type=int, default=1, help="TensorFlow inter-op threads")
    parser.add_argument("--tf-call", choices=("function", "predict", "call"), default="function",
                        help="a tf.function of model(x, training=False) (default: TF's fastest here), "
                             "model.predict (their script's call) or eager model(x, training=False)")
    parser.add_argument("--tf-python", default=str(ROOT / ".venv-tf" / "bin" / "python"))
    parser.add_argument("--check-golden", action="store_true",
                        help="first check the TF side against the golden outputs at 512²")
    parser.add_argument("--profile", type=int, default=0, metavar="N",
                        help="print the top N ops by self CPU time of one rsadapt forward")
    parser.add_argument("--readme", action="store_true", help="write the table into README.md (bench_keras block)")
    parser.add_argument("--worker", choices=("tf", "torch"), help=argparse.SUPPRESS)
    parser.add_argument("--model", choices=list(MODELS), help=argparse.SUPPRESS)
    parser.add_argument("--left", help=argparse.SUPPRESS)
    parser.add_argument("--right", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        return worker(args)
    if args.runs < 1:
        parser.error("--runs must be at least 1")
    problem = check_setup(args)
    if problem:
        print(problem, file=sys.stderr)
        return 2
    import tifffile

    start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="bench_keras_") as tmpdir:
        tmp = Path(tmpdir)
        left, right = tmp / "left.npy", tmp / "right.npy"
        np.save(left, tifffile.imread(DATA / "left" / f"{TILE}_LEFT_RGB.tif"))
        np.save(right, tifffile.imread(DATA / "right" / f"{TILE}_RIGHT_RGB.tif"))
        size = np.load(left).shape
        if args.check_golden:
            for name in args.models:
                print(check_golden(args, name, tmp), flush=True)
        rows = []
        for name in args.models:
            rows.append(bench(args, name, left, right, tmp))
            r = rows[-1]
            print(f"  {r['model']}: wall s tf {', '.join(f'{t:.2f}' for t in r['times']['tf'])}, "
                  f"rsadapt {', '.join(f'{t:.2f}' for t in r['times']['torch'])}; CPU s (median) tf {r['tf_cpu']:.1f}, "
                  f"rsadapt {r['torch_cpu']:.1f}; other processes kept {r['others']:.1f} of {os.cpu_count()} "
                  f"cores busy (median); per-run peak (steady state) "
                  f"tf {max(r['run_peaks']['tf'], default=float('nan')):.0f} MB, "
                  f"rsadapt {max(r['run_peaks']['torch'], default=float('nan')):.0f} MB", flush=True)
    info_tf, info_torch = rows[0]["tf_info"], rows[0]["torch_info"]
    print(f"\n{TILE} {size[0]}×{size[1]}, {args.runs} interleaved runs after a warm-up, median wall s; "
          f"TF {info_tf['tf']} ({info_tf['keras']}, oneDNN {info_tf['onednn']}, {info_tf['threads']}, "
          f"{args.tf_call}); torch {info_torch['torch']} ({info_torch['threads']} threads)")
    print(f"{'model':<12} {'TF s':>7} {'rsadapt s':>9} {'speed-up':>8} {'TF peak MB':>10} {'rsadapt peak MB':>15} "
          f"{'mean|Δ|':>9} {'p99|Δ|':>9} {'max|Δ|':>9} {'CPU-s speed-up':>14}")
    for r in rows:
        print(f"{r['model']:<12} {r['tf_s']:>7.2f} {r['torch_s']:>9.2f} {r['speedup']:>7.2f}× {r['tf_mb']:>10.0f} "
              f"{r['torch_mb']:>15.0f} {r['mean']:>9.1e} {r['p99']:>9.1e} {r['max']:>9.1e} {r['cpu_speedup']:>13.2f}×")
    if args.readme:
        write_readme(rows, args, size, info_tf, info_torch)
    for r in rows:
        if r["profile"]:
            print(f"\nrsadapt {r['model']} forward, top {args.profile} ops by self CPU time:\n{r['profile']}")
    print(f"(total {time.perf_counter() - start:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
