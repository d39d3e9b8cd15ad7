"""Shared helpers for the GPU benchmarks: timing, the card's matrix rate, the reference import, table output."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
import types
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

RELEASE = dict(cameras=("cam_high", "cam_low", "cam_right_wrist"), image_size=(224, 224), proprio_dim=14,
               action_dim=14, chunk=100)


def time_calls(fn, n: int, warmup: int = 3, sync=None) -> np.ndarray:
    """Wall time (s) of each of `n` calls of `fn()` after `warmup` calls; `sync(out)` blocks on the result."""
    for _ in range(warmup):
        out = fn()
        if sync:
            sync(out)
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        out = fn()
        if sync:
            sync(out)
        times.append(time.perf_counter() - t0)
    return np.asarray(times)


def time_back_to_back(fn, n: int, warmup: int = 3, sync=None, blocks: int = 3) -> float:
    """Seconds per call of `n` calls of `fn()` issued back to back with one `sync` at the end (the median of
    `blocks` such blocks): what a training loop that does not wait for each step sees, since the host
    dispatches the next step while the device runs this one. `time_calls` syncs after every call, so it also
    counts the device's idle time between the sync and the next step's first kernel."""
    out = None
    for _ in range(warmup):
        out = fn()
    if sync and out is not None:
        sync(out)
    per_call = []
    for _ in range(blocks):
        t0 = time.perf_counter()
        for _ in range(n):
            out = fn()
        if sync:
            sync(out)
        per_call.append((time.perf_counter() - t0) / n)
    return float(np.median(per_call))


def jaxpr_flops(fn, *args) -> float:
    """Matmul + convolution FLOPs of fn(*args), counted on its jaxpr (2 per multiply-add).

    Backend independent (XLA's GPU cost analysis does not see cuBLAS/cuDNN calls) and nothing runs. A grad
    inside fn appears as explicit transposed dots/convs, so a training step counts forward + backward. scan
    bodies count `length` times, a Pallas kernel's body once per program of its grid, cond the costliest
    branch, while bodies once; elementwise work is ignored.
    """
    import jax
    return float(_jaxpr_flops(jax.make_jaxpr(fn)(*args).jaxpr))


def model_flops(make_fn, *args) -> float:
    """`jaxpr_flops` of the model as specified, with the ResNet-18 stem counted as its direct 7x7 conv: the
    space-to-depth form that runs adds zero kernel taps and a zero channel, work the model does not need (about
    1% of a dit_release training step), and so does the phase stem at inference (`vision.STEM_PHASES`: 2.9x the
    stem's FLOPs), so MFU counts only the model's FLOPs. Attention with dropout is counted as XLA's einsum path
    (`nn.TRAIN_ATTENTION = "xla"`): the Pallas kernels' recomputation in the backward pass and their padded
    tiles are not the model's work.

    `make_fn()` must return a fresh function: traces are cached by function identity, so tracing the function
    that is then compiled, with the flag changed, could hand its compiled program this trace's stem.
    """
    from ditjax import nn, vision
    saved = vision.STEM_SPACE_TO_DEPTH, vision.STEM_PHASES, nn.TRAIN_ATTENTION
    vision.STEM_SPACE_TO_DEPTH = vision.STEM_PHASES = False
    nn.TRAIN_ATTENTION = "xla"
    try:
        return jaxpr_flops(make_fn(), *args)
    finally:
        vision.STEM_SPACE_TO_DEPTH, vision.STEM_PHASES, nn.TRAIN_ATTENTION = saved


def _jaxpr_flops(jaxpr) -> int:
    import math
    import jax.extend.core as jcore
    total = 0
    for e in jaxpr.eqns:
        name = e.primitive.name
        if name == "dot_general":
            (lc, _), _ = e.params["dimension_numbers"]
            lhs = e.invars[0].aval.shape
            total += 2 * math.prod(e.outvars[0].aval.shape) * math.prod(lhs[i] for i in lc)
        elif name == "conv_general_dilated":
            rhs = e.invars[1].aval.shape
            spec = e.params["dimension_numbers"].rhs_spec  # (out feature, in feature, *spatial)
            per_out = rhs[spec[1]] * math.prod(rhs[d] for d in spec[2:])
            total += 2 * math.prod(e.outvars[0].aval.shape) * per_out
        else:
            subs = []
            for v in e.params.values():
                for x in (v if isinstance(v, (tuple, list)) else (v,)):
                    if isinstance(x, jcore.ClosedJaxpr):
                        subs.append(x.jaxpr)
                    elif isinstance(x, jcore.Jaxpr):
                        subs.append(x)
            if not subs:
                continue
            counts = [_jaxpr_flops(j) for j in subs]
            if name == "scan":
                total += e.params["length"] * sum(counts)
            elif name == "pallas_call":   # the kernel's body is one program of its grid
                total += math.prod(e.params["grid_mapping"].grid) * sum(counts)
            elif name == "cond":
                total += max(counts)
            else:
                total += sum(counts)
    return total


def jax_bf16_matmul_tflops(n: int = 8192, iters: int = 20, warmup_s: float = 1.0, blocks: int = 5) -> float:
    """Measured dense bf16 matmul rate of the current device (TFLOP/s), the denominator of MFU and of the
    rollout's fraction of peak: the best of `blocks` blocks of `iters` back-to-back [n, n] matmuls, one sync per
    block, after `warmup_s` seconds of the same matmuls. Timing every call alone, after three warm-up calls,
    read 509-612 TFLOP/s on one H100 within one session (twenty-sixth): the host's sync between calls, and
    clocks that had not yet risen after idle, were in the number."""
    import jax
    import jax.numpy as jnp
    a = jax.random.normal(jax.random.PRNGKey(0), (n, n), jnp.bfloat16)
    b = jax.random.normal(jax.random.PRNGKey(1), (n, n), jnp.bfloat16)
    f = jax.jit(lambda x, y: x @ y)
    f(a, b).block_until_ready()
    t_end = time.perf_counter() + warmup_s
    while time.perf_counter() < t_end:
        f(a, b).block_until_ready()
    best = float("inf")
    for _ in range(blocks):
        best = min(best, time_back_to_back(lambda: f(a, b), iters, warmup=0, sync=lambda o: o.block_until_ready(),
                                           blocks=1))
    return 2 * n ** 3 / best / 1e12


def stub_reference_imports() -> None:
    """Stub what the reference imports but the ResNet-GN DiT path never uses: r3m and timm (its ViT)."""
    import importlib.machinery
    import importlib.util
    if "r3m" not in sys.modules and importlib.util.find_spec("r3m") is None:
        mod = types.ModuleType("r3m")
        mod.__spec__ = importlib.machinery.ModuleSpec("r3m", None)  # diffusers probes packages via find_spec
        mod.load_r3m = lambda *a, **k: None
        sys.modules["r3m"] = mod
    if "timm" not in sys.modules and importlib.util.find_spec("timm") is None:
        import torch
        vt = types.ModuleType("timm.models.vision_transformer")
        vt.VisionTransformer = type("VisionTransformer", (torch.nn.Module,), {})
        vt.resize_pos_embed = lambda *a, **k: None
        models = types.ModuleType("timm.models")
        models.vision_transformer = vt
        timm = types.ModuleType("timm")
        timm.models = models
        for m, n in ((vt, "timm.models.vision_transformer"), (models, "timm.models"), (timm, "timm")):
            m.__spec__ = importlib.machinery.ModuleSpec(n, None)
        sys.modules.update({"timm": timm, "timm.models": models, "timm.models.vision_transformer": vt})


def build_reference_agent(ref_path: str, cfg_kwargs: dict | None = None):
    """The reference DiffusionTransformerAgent (dit-policy release config), built from its own code."""
    sys.path.insert(0, str(ref_path))
    stub_reference_imports()
    from data4robotics.models.diffusion import DiffusionTransformerAgent
    from data4robotics.models.resnet import ResNet
    kw = dict(size=18, weights=None, restore_path="", avg_pool=False, conv_repeat=0,
              norm_cfg=dict(name="group_norm", num_groups=16))
    features = ResNet(**kw)
    agent_kw = dict(features=features, odim=14, n_cams=3, use_obs="add_token", ac_dim=14, ac_chunk=100,
                    train_diffusion_steps=100, eval_diffusion_steps=10, dropout=0.1,
                    noise_net_kwargs=dict(time_dim=256, hidden_dim=512, num_blocks=6, dim_feedforward=2048,
                                          dropout=0.1, nhead=8, activation="gelu"))
    agent_kw.update(cfg_kwargs or {})
    return DiffusionTransformerAgent(**agent_kw)


def run_isolated(script: Path, args: list[str], timeout: int = 900) -> dict:
    """Run one benchmark case in a fresh process (clean peak-memory counters); returns its RESULT json."""
    try:
        proc = subprocess.run([sys.executable, str(script)] + args, capture_output=True, text=True, timeout=timeout,
                              env=dict(os.environ, PYTHONUNBUFFERED="1"))
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {timeout} s", "args": args}
    lines = [l for l in proc.stdout.splitlines() if l.startswith("RESULT ")]
    if proc.returncode != 0 or not lines:
        return {"error": (proc.stderr or proc.stdout)[-1500:], "args": args}
    return json.loads(lines[-1][len("RESULT "):])


def emit(result: dict) -> None:
    print("RESULT " + json.dumps(result), flush=True)


def markdown_table(rows: list[dict], cols: list[tuple[str, str]]) -> str:
    head = "| " + " | ".join(c[1] for c in cols) + " |"
    sep = "| " + " | ".join("---" for _ in cols) + " |"
    body = []
    for r in rows:
        cells = []
        for key, _ in cols:
            v = r.get(key, "")
            cells.append(f"{v:.4g}" if isinstance(v, float) else str(v))
        body.append("| " + " | ".join(cells) + " |")
    return "\n".join([head, sep] + body)


def device_name() -> str:
    try:
        import jax
        return jax.devices()[0].device_kind
    except Exception:  # pragma: no cover - informative only
        return "unknown"


# ----------------------------------------------------------------------------------------------- kernel profile

KERNEL_CLASSES = (  # (class, substrings of the kernel name), first match wins; lower-case names
    ("convolution (cuDNN)", ("cudnn", "implicit_gemm", "wgrad", "dgrad", "fprop", "convolve")),
    ("matmul (cuBLAS/cutlass)", ("gemm", "cutlass", "xmma", "cublas", "sm90_", "nvjet", "triton_gemm")),
    ("attention (fused)", ("flash", "fmha", "attention")),
    ("reduction fusion (norm statistics, sums)", ("reduce", "reduction")),
    ("loop/elementwise fusion", ("fusion", "loop_", "input_", "wrapped_")),
    ("copy / transpose", ("copy", "transpose", "memcpy", "memset")),
)


def kernel_class(name: str) -> str:
    low = name.lower()
    for cls, keys in KERNEL_CLASSES:
        if any(k in low for k in keys):
            return cls
    return "other"


def busy_time(spans) -> float:
    """Length of the union of (start, end) intervals: kernels overlapping on several streams count once."""
    busy, end = 0.0, float("-inf")
    for s, t in sorted(spans):
        if t > end:
            busy += t - max(s, end)
            end = t
    return busy


def kernel_profile(fn, iters: int, trace_dir: str, top: int = 20) -> dict:
    """GPU kernel time of `iters` calls of fn() (after it has run once), from a jax.profiler trace.

    Returns per-call milliseconds: wall, GPU busy (union of kernel intervals), kernel count, time per kernel
    class (KERNEL_CLASSES) and the `top` kernels by total time. busy/wall near 1 means the GPU is the limit;
    well below 1 means launch gaps or host work (the batch-1 latency case).
    """
    import glob
    import jax
    from jax._src.profiler import ProfileData
    jax.block_until_ready(fn())
    jax.profiler.start_trace(trace_dir)
    t0 = time.perf_counter()
    for _ in range(iters):
        out = fn()
    jax.block_until_ready(out)
    wall = time.perf_counter() - t0
    jax.profiler.stop_trace()
    path = sorted(glob.glob(f"{trace_dir}/**/*.xplane.pb", recursive=True), key=os.path.getmtime)[-1]
    data = ProfileData.from_file(path)
    events, names = [], set()
    for plane in data.planes:
        if not plane.name.startswith("/device:GPU"):
            continue
        lines = list(plane.lines)
        names.update(l.name for l in lines)
        streams = [l for l in lines if l.name.lower().startswith("stream")]
        # "XLA Ops"/"XLA Modules" lines repeat the stream events as derived ranges
        for line in streams or [l for l in lines if "xla" not in l.name.lower()]:
            events.extend((e.name, e.start_ns, e.duration_ns) for e in line.events)
    return dict(summarize_kernels(events, iters, wall, top), gpu_lines=sorted(names)[:12])


SHORT_KERNEL_US = 5.0  # kernels shorter than this are mostly launch cost: many of them mean a launch-bound call


def summarize_kernels(events, iters: int, wall_s: float, top: int = 20) -> dict:
    """Per-call summary of GPU kernel events (name, start_ns, duration_ns) from `iters` calls: wall, busy
    (union of intervals), kernel count, time and launches per class, the kernels shorter than
    SHORT_KERNEL_US (count and time: where launches, not work, set the pace), and the `top` kernels."""
    kernels = {}
    for name, _, dur in events:
        kernels.setdefault(name, [0.0, 0])
        kernels[name][0] += dur
        kernels[name][1] += 1
    per = 1e6 * iters  # ns per call -> ms per call
    classes, launches = {}, {}
    for name, (ns, n) in kernels.items():
        cls = kernel_class(name)
        classes[cls] = classes.get(cls, 0.0) + ns / per
        launches[cls] = launches.get(cls, 0) + n / iters
    short = [dur for _, _, dur in events if dur < SHORT_KERNEL_US * 1e3]
    ranked = sorted(kernels.items(), key=lambda kv: -kv[1][0])[:top]
    return {"wall_ms": wall_s * 1e3 / iters, "busy_ms": busy_time([(t, t + d) for _, t, d in events]) / per,
            "kernels_per_call": len(events) / iters,
            "short_per_call": len(short) / iters, "short_ms": sum(short) / per,
            "classes": dict(sorted(classes.items(), key=lambda kv: -kv[1])),
            "class_launches": launches,
            "top": [{"kernel": n[:90], "class": kernel_class(n), "ms": ns / per, "calls": c / iters}
                    for n, (ns, c) in ranked]}


_HLO_INSTR = re.compile(r"^\s*(?:ROOT\s+)?%(?P<name>[\w.\-]+) = (?P<shape>.+?) (?P<op>[a-z][\w\-]*)\(")
_HLO_SKIP = {"parameter", "constant", "broadcast", "bitcast", "tuple", "get-tuple-element", "iota"}


def _hlo_frames(text: str) -> dict[int, list[tuple[str, str, int]]]:
    """An optimised module's StackFrames section -> {frame id: [(file, function, line), ...] innermost first}.
    A frame's parent_frame_id is one more than the parent's id; 0 means none (checked on nested functions)."""
    sections, cur = {}, None
    for line in text.splitlines():
        if line in ("FileNames", "FunctionNames", "FileLocations", "StackFrames"):
            cur = sections.setdefault(line, {})
        elif cur is not None and line[:1].isdigit():
            k, v = line.split(" ", 1)
            cur[int(k)] = v
        elif line.startswith("%") or line.startswith("ENTRY"):
            break
    files = {k: v.strip('"') for k, v in sections.get("FileNames", {}).items()}
    funcs = {k: v.strip('"') for k, v in sections.get("FunctionNames", {}).items()}
    locs, frames = {}, {}
    for k, v in sections.get("FileLocations", {}).items():
        f = dict(kv.split("=") for kv in v.strip("{}").split())
        locs[k] = (files.get(int(f["file_name_id"]), "?"), funcs.get(int(f["function_name_id"]), "?"), int(f["line"]))
    raw = {k: dict(kv.split("=") for kv in v.strip("{}").split()) for k, v in sections.get("StackFrames", {}).items()}
    for k in raw:
        chain, seen, f = [], set(), k
        while f in raw and f not in seen and len(chain) < 8:
            seen.add(f)
            chain.append(locs.get(int(raw[f]["file_location_id"]), ("?", "?", 0)))
            f = int(raw[f]["parent_frame_id"]) - 1
        frames[k] = chain
    return frames


def hlo_fusion_sources(text: str, package: str = "ditjax") -> dict[str, dict]:
    """Where each fusion of an optimised HLO module (`compiled.as_text()`) comes from, so a kernel profile's
    fusion names (`loop_select_fusion_1`) can be read as code: {instruction name: {"shape", "ops" (the fused
    computation's opcodes by count, bookkeeping ops left out), "source" (the `package` lines its instructions
    were traced from, most instructions first, as "file.py:line function"), "backward" (its JAX op is under a
    transpose: the backward pass)}}."""
    frames = _hlo_frames(text)
    comps, cur, calls = {}, None, {}
    for line in text.splitlines():
        if not line.startswith(" ") and line.rstrip().endswith("{") and (line.startswith("%") or
                                                                         line.startswith("ENTRY")):
            cur = comps.setdefault(line.split()[1 if line.startswith("ENTRY") else 0].lstrip("%"), [])
            continue
        if line.startswith("}"):
            cur = None
            continue
        m = _HLO_INSTR.match(line)
        if cur is None or not m:
            continue
        sf = re.search(r"stack_frame_id=(\d+)", line)
        cur.append((m["op"], int(sf.group(1)) if sf else None))
        c = re.search(r"calls=%([\w.\-]+)", line)
        if m["op"] == "fusion" and c:
            opn = re.search(r'op_name="([^"]*)"', line)
            calls[m["name"]] = (m["shape"], c.group(1), opn.group(1) if opn else "")
    out = {}
    for name, (shape, comp, op_name) in calls.items():
        ops, where = {}, {}
        for op, sf in comps.get(comp, []):
            if op not in _HLO_SKIP:
                ops[op] = ops.get(op, 0) + 1
            chain = frames.get(sf, []) if sf else []
            inner = next(((f, fn, ln) for f, fn, ln in chain if package in f.replace("\\", "/").split("/")), None)
            if inner:
                key = f"{Path(inner[0]).name}:{inner[2]} {inner[1]}"
                where[key] = where.get(key, 0) + 1
        out[name] = {"shape": re.sub(r"\{[^}]*\}", "", shape),  # layouts left out, tuple shapes too
                     "ops": dict(sorted(ops.items(), key=lambda kv: -kv[1])),
                     "source": [k for k, _ in sorted(where.items(), key=lambda kv: -kv[1])],
                     "backward": "transpose(" in op_name}
    return out


def annotate_kernels(prof: dict, hlo_text: str) -> dict:
    """Adds a "source" entry to each of a kernel profile's top kernels that is an XLA fusion of `hlo_text`:
    its output shape, its three most frequent ops and the ditjax lines it was traced from."""
    info = hlo_fusion_sources(hlo_text)
    # the GPU names a fusion's kernel after the instruction with "." as "_" (loop_add_fusion.6 -> _6)
    info.update({k.replace(".", "_"): v for k, v in list(info.items())})
    for row in prof.get("top", []):
        f = info.get(row["kernel"])
        if f:
            ops = ", ".join(f"{k} x{v}" if v > 1 else k for k, v in list(f["ops"].items())[:3])
            row["source"] = (f"{'bwd' if f['backward'] else 'fwd'} {f['shape']}; {ops}; "
                             + " / ".join(f["source"][:2]))
    return prof


def profile_markdown(title: str, prof: dict) -> str:
    head = (f"### {title}\n\nper call: wall {prof['wall_ms']:.2f} ms, GPU busy {prof['busy_ms']:.2f} ms "
            f"({prof['busy_ms'] / max(prof['wall_ms'], 1e-9):.0%}), {prof['kernels_per_call']:.0f} kernels")
    if "short_per_call" in prof:
        head += (f", of which {prof['short_per_call']:.0f} shorter than {SHORT_KERNEL_US:g} us "
                 f"({prof['short_ms']:.2f} ms)")
    head += "\n\n"
    counts = prof.get("class_launches", {})
    cls = markdown_table([{"class": k, "ms": v, "share": v / max(prof['busy_ms'], 1e-9), "n": counts.get(k, "")}
                          for k, v in prof["classes"].items()], [("class", "kernel class"), ("ms", "ms/call"),
                                                                 ("share", "of busy"), ("n", "launches/call")])
    cols = [("kernel", "kernel"), ("class", "class"), ("ms", "ms/call"), ("calls", "launches/call")]
    if any("source" in r for r in prof["top"]):
        cols.append(("source", "HLO fusion: shape; ops; traced from"))
    top = markdown_table(prof["top"], cols)
    return head + cls + "\n\n" + top + "\n"
