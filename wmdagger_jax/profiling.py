"""Where a jitted program's time goes: a `jax.profiler` trace summed per HLO instruction and per kind.

    summary = profiling.profile(compiled, run_one_step, steps=5, trace_dir="/tmp/prof")

runs `run_one_step` `steps` times under `jax.profiler.trace` (with the Perfetto JSON export), reads the
trace back with the standard library, keeps the events of `compiled`'s HLO module (GPU: the kernels
on the device's streams, or its derived "XLA Ops" line; CPU: the thunk executor's per-instruction
events) and adds up their
durations per HLO instruction (the `hlo_op` each event carries). Each instruction is given a kind from
the compiled program's own HLO text (`compiled.as_text()`), looking inside fusions:

    attention    a fused-attention custom call (cuDNN's fMHA / flash attention)
    matmul       dot, a GEMM custom call (cuBLAS, Triton), or a fusion around one
    convolution  convolution, a cuDNN convolution call, or a fusion around one
    reduction    a fusion or op with a reduce (norms, softmax, the loss's sums, the optimiser's norms)
    layout       data movement only (copy, transpose, slice, concatenate, gather, dynamic-update-slice)
    elementwise  any other fusion or op (AdaLN's modulations, activations, the optimiser's updates)
    collective   all-reduce, all-gather, reduce-scatter, all-to-all, collective-permute
    control      while / conditional / call (their children are counted themselves; left out of totals)
    opaque       a GPU command buffer (a CUDA graph XLA launches as one event, e.g. "command_buffer_30"):
                 its kernels are not in the trace. `expose_kernels()` before JAX starts its backends turns
                 XLA's command buffers off so that every kernel is its own event (`python -m
                 wmdagger_jax.bench world_model --profile` does it); measured on an H200, the train step
                 was one 36.9 ms command buffer with them on (BENCHMARKS.md)

The summary (a dict, JSON-ready) holds per kind the milliseconds a step and the share of the counted
time, the busy fraction (the union of counted events over the traced wall time: what is left is host
work, launch gaps and waits), and the slowest instructions, overall and of each kind, with their JAX
source names (the `op_name` metadata). Only the standard library reads the trace: no TensorBoard or xprof install.
"""

from __future__ import annotations

import glob
import gzip
import json
import os
import re
import time

import jax

from wmdagger_jax import parallel

KINDS = ("attention", "matmul", "convolution", "reduction", "layout", "elementwise", "collective", "opaque")
KERNELS_FLAG = "--xla_gpu_enable_command_buffer="  # XLA:GPU launches every kernel itself (no CUDA graphs)

_INST = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=\s*(.*)$")
_COMP = re.compile(r"^\s*(?:ENTRY\s+)?%?([\w.\-]+)\s*\(.*\{\s*$")
_LAYOUT_OPS = {"copy", "transpose", "slice", "dynamic-slice", "dynamic-update-slice", "concatenate", "pad",
               "broadcast", "reshape", "bitcast", "gather", "scatter", "reverse", "copy-start", "copy-done",
               "iota", "constant", "parameter", "get-tuple-element", "tuple", "bitcast-convert"}
_COLLECTIVES = ("all-reduce", "all-gather", "reduce-scatter", "all-to-all", "collective-permute")
_CONTROL = {"while", "conditional", "call", "async-start", "async-done", "async-update"}


def _opcode(rest: str) -> str:
  """The opcode after an instruction's result type (which may be a tuple in parentheses)."""
  i = 0
  if rest.startswith("("):
    depth = 0
    for i, ch in enumerate(rest):
      depth += ch == "("
      depth -= ch == ")"
      if depth == 0:
        break
    i += 1
  else:
    i = rest.find(" ")
  m = re.match(r"\s*([\w\-]+)\(", rest[i:])
  return m.group(1) if m else ""


def parse_hlo(text: str) -> dict[str, dict]:
  """Every instruction of an HLO module's text, by name: opcode, called computations, custom-call
  target, fusion kind (kCustom fusions: the backend config's kind, e.g. __triton_gemm), op_name."""
  comps: dict[str, list[str]] = {}
  insts: dict[str, dict] = {}
  current = None
  for line in text.splitlines():
    m = _COMP.match(line)
    if m and "=" not in line.split("(")[0]:
      current = m.group(1)
      comps[current] = []
      continue
    if line.strip() == "}":
      current = None
      continue
    m = _INST.match(line)
    if not m or current is None:
      continue
    name, rest = m.groups()
    calls = re.findall(r"(?:calls|to_apply|body|condition|branch_computations)=\{?%?([\w.\-]+)", rest)
    target = re.search(r'custom_call_target="([^"]+)"', rest)
    fkind = re.search(r'"kind":"([^"]+)"', rest)
    op_name = re.search(r'op_name="([^"]+)"', rest)
    insts[name] = {"opcode": _opcode(rest), "calls": calls, "target": target.group(1) if target else "",
                   "fusion_kind": fkind.group(1) if fkind else "", "op_name": op_name.group(1) if op_name else "",
                   "computation": current}
    comps[current].append(name)
  for inst in insts.values():
    inst["children"] = [c for comp in inst["calls"] for c in comps.get(comp, [])]
  return insts


def _custom_kind(target: str) -> str:
  t = target.lower()
  if "fmha" in t or "flash" in t or "attention" in t:
    return "attention"
  if "gemm" in t or "matmul" in t or "cublas" in t:
    return "matmul"
  if "conv" in t:
    return "convolution"
  return "elementwise"


def classify(name: str, insts: dict[str, dict]) -> str:
  """The kind of one instruction (module docstring), looking through the computations it calls."""
  inst = insts[name]
  op = inst["opcode"]
  if op in _CONTROL:
    return "control"
  if op.startswith(_COLLECTIVES):
    return "collective"
  if op == "custom-call":
    return _custom_kind(inst["target"])
  if op == "dot":
    return "matmul"
  if op == "convolution":
    return "convolution"
  if op in ("reduce", "reduce-window", "select-and-scatter"):
    return "reduction"
  if op == "fusion":
    if inst["fusion_kind"] and ("gemm" in inst["fusion_kind"] or "cublas" in inst["fusion_kind"]):
      return "matmul"
    kinds = {classify(c, insts) for c in inst["children"]}
    for k in ("attention", "matmul", "convolution", "collective", "reduction", "elementwise"):
      if k in kinds:
        return k
    return "layout"
  if op in _LAYOUT_OPS:
    return "layout"
  return "elementwise"


def expose_kernels() -> bool:
  """Adds KERNELS_FLAG to XLA_FLAGS (unless it names xla_gpu_enable_command_buffer already, or JAX's
  backends have started: then it is too late) so that a GPU trace shows each kernel, not the command
  buffers that hold them; returns whether XLA_FLAGS now sets command buffers. XLA:CPU ignores the flag.
  The programs compiled with it may run a little slower than without (no CUDA graphs): time them apart."""
  flags = os.environ.get("XLA_FLAGS", "")
  name = KERNELS_FLAG.split("=")[0]
  if name in flags:
    return True
  if parallel.backends_started():
    return False
  os.environ["XLA_FLAGS"] = (flags + " " + KERNELS_FLAG).strip()
  return True


def _event_kind(op: str, insts: dict[str, dict]) -> str:
  if op in insts:
    return classify(op, insts)
  return "opaque" if op.startswith("command_buffer") else "elementwise"


def latest_trace(trace_dir: str) -> str:
  files = sorted(glob.glob(os.path.join(trace_dir, "plugins", "profile", "*", "perfetto_trace.json.gz")),
                 key=os.path.getmtime)
  if not files:
    raise FileNotFoundError(f"{trace_dir}: no plugins/profile/*/perfetto_trace.json.gz (a jax.profiler.trace "
                            "made with create_perfetto_trace=True was expected)")
  return files[-1]


_DERIVED_LINES = ("XLA Modules", "XLA Ops", "Steps", "Framework", "Source", "TraceMe", "Launch Stats")


def op_events(trace_path: str, module: str, names=None) -> tuple[str, list[tuple[str, float, float]]]:
  """(source, [(hlo_op, start_us, duration_us)]) of the trace's events of HLO module `module`. Sources,
  the first that has events: "kernels" (the device's stream events carrying an hlo_op of the module),
  "xla_ops" (the device's derived "XLA Ops" line, an op per event, kept where its name is in `names`),
  "host" (no device in the trace: the CPU thunk executor's per-instruction events)."""
  with gzip.open(trace_path, "rt") as f:
    data = json.load(f)
  events = data["traceEvents"] if isinstance(data, dict) else data
  procs, threads = {}, {}
  for e in events:
    if e.get("ph") == "M" and e.get("name") == "process_name":
      procs[e["pid"]] = e["args"]["name"]
    elif e.get("ph") == "M" and e.get("name") == "thread_name":
      threads[(e["pid"], e["tid"])] = e["args"]["name"]
  device_pids = {p for p, n in procs.items() if "/device:" in n}
  kernels, xla_ops, host = [], [], []
  for e in events:
    if e.get("ph") != "X":
      continue
    args = e.get("args") or {}
    line = threads.get((e.get("pid"), e.get("tid")), "")
    of_module = str(args.get("hlo_module", "")).startswith(module)
    row = (args.get("hlo_op", e.get("name", "")), float(e["ts"]), float(e.get("dur", 0.0)))
    if e.get("pid") in device_pids:
      if line == "XLA Ops" and (names is None or row[0] in names) and (of_module or "hlo_module" not in args):
        xla_ops.append(row)
      elif "hlo_op" in args and of_module and not any(d in line for d in _DERIVED_LINES):
        kernels.append(row)
    elif "hlo_op" in args and of_module:
      host.append(row)
  if device_pids:
    return ("kernels", kernels) if kernels else ("xla_ops", xla_ops)
  return "host", host


def _union_us(spans: list[tuple[float, float]]) -> float:
  total, end = 0.0, float("-inf")
  for s, d in sorted(spans):
    if s + d > end:
      total += s + d - max(s, end)
      end = s + d
  return total


def summarize(events, insts: dict[str, dict], steps: int, wall_s: float, top: int = 12, per_kind: int = 4) -> dict:
  """Milliseconds a step per kind and per instruction (the `top` slowest, and the `per_kind` slowest of
  each kind), shares, and the busy fraction (module docstring)."""
  kind = {op: _event_kind(op, insts) for op in {e[0] for e in events}}
  per_op: dict[str, float] = {}
  spans = []
  for op, ts, dur in events:
    if kind[op] == "control":
      continue
    per_op[op] = per_op.get(op, 0.0) + dur
    spans.append((ts, dur))
  counted_us = sum(per_op.values())
  by_kind = dict.fromkeys(KINDS, 0.0)
  for op, us in per_op.items():
    by_kind[kind[op]] += us
  ms = lambda us: us / 1e3 / steps  # noqa: E731
  ranked = sorted(per_op.items(), key=lambda kv: -kv[1])
  slowest = ranked[:top]
  row = lambda op, us: {"op": op, "kind": kind[op], "ms_per_step": ms(us),  # noqa: E731
                        "op_name": insts.get(op, {}).get("op_name", "")[-120:]}
  return {"steps": steps, "wall_ms_per_step": 1e3 * wall_s / steps, "counted_ms_per_step": ms(counted_us),
          "busy_fraction": _union_us(spans) / (1e6 * wall_s) if wall_s > 0 else None,
          "events": len(events),
          "ms_per_step": {k: ms(v) for k, v in by_kind.items()},
          "share": {k: (v / counted_us if counted_us else 0.0) for k, v in by_kind.items()},
          "slowest": [row(op, us) for op, us in slowest],
          # the slowest few of each kind with any time: what the reductions or the elementwise work are,
          # when one kind (attention's repeated layers, say) fills the overall list
          "slowest_by_kind": {k: [row(op, us) for op, us in [r for r in ranked if kind[r[0]] == k][:per_kind]]
                              for k in KINDS if by_kind[k] > 0}}


def module_name(hlo_text: str) -> str:
  m = re.match(r"\s*HloModule\s+([\w.\-]+)", hlo_text)
  if not m:
    raise ValueError("not an HLO module's text: expected it to start with 'HloModule <name>'")
  return m.group(1)


def profile(compiled, run_step, steps: int, trace_dir: str) -> dict:
  """Trace `steps` calls of `run_step` (one call of `compiled` each, blocking on its result) and
  summarise the compiled module's events (module docstring). `run_step` is called once untraced first."""
  if steps < 1:
    raise ValueError(f"steps={steps}: expected at least one step to trace")
  text = compiled.as_text()
  insts = parse_hlo(text)
  jax.block_until_ready(run_step())
  with jax.profiler.trace(trace_dir, create_perfetto_trace=True):
    t0 = time.perf_counter()
    for _ in range(steps):
      jax.block_until_ready(run_step())
    wall = time.perf_counter() - t0
  source, events = op_events(latest_trace(trace_dir), module_name(text), names=set(insts))
  if not events:
    raise RuntimeError(f"the trace in {trace_dir} holds no events of module {module_name(text)!r}; is the "
                       "profiler able to see this backend's ops?")
  return {"source": source, **summarize(events, insts, steps, wall)}


# ----------------------------------------------------------------------------------------------------
# Compilation: how much of a stretch of code was JAX compiling, and how much the persistent cache saved

_COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"  # XLA's compile, or its load from the cache
_TRACE_EVENTS = ("/jax/core/compile/jaxpr_trace_duration", "/jax/core/compile/jaxpr_to_mlir_module_duration")
_HIT_EVENT, _MISS_EVENT = "/jax/compilation_cache/cache_hits", "/jax/compilation_cache/cache_misses"
_SAVED_EVENT = "/jax/compilation_cache/compile_time_saved_sec"


class compile_stats:
  """`with profiling.compile_stats() as stats:` counts what JAX compiles inside the block, from
  `jax.monitoring`'s events (every thread's, nested blocks each counting their own and their inner
  blocks'). After the block `stats.summary()` is {"compile_seconds": XLA's compile time, a program
  loaded from the persistent cache counted with its load time; "trace_seconds": tracing and lowering to
  MLIR; "programs": programs compiled or loaded; "cache_hits" / "cache_misses": the persistent
  cache's answers (0 / 0 when none is configured); "cache_saved_seconds": compile time the hits saved;
  "slowest": the jitted functions that took the most compile time, [{"fun": JAX's name for it, e.g.
  "jit(step)", "programs": how many programs it compiled (one per new shape or static argument),
  "seconds"}], at most TOP_FUNCTIONS of them, where JAX names the function in its event}, or {} where
  this JAX lacks `jax.monitoring`'s listener API.
  The pipeline writes it into each stage's completion record (`compile`), so a stage's fixed cost
  shows beside its wall time."""

  def __init__(self):
    import threading  # noqa: PLC0415
    self._lock = threading.Lock()
    self.compile_seconds = self.trace_seconds = self.cache_saved_seconds = 0.0
    self.programs = self.cache_hits = self.cache_misses = 0
    self.by_function: dict[str, list] = {}  # fun_name -> [programs, seconds]

  def _on_duration(self, event: str, duration: float, *_, **metadata):  # JAX's (event, duration, **metadata)
    with self._lock:
      if event == _COMPILE_EVENT:
        self.compile_seconds += duration
        self.programs += 1
        name = metadata.get("fun_name")
        if name:
          entry = self.by_function.setdefault(str(name), [0, 0.0])
          entry[0] += 1
          entry[1] += duration
      elif event in _TRACE_EVENTS:
        self.trace_seconds += duration
      elif event == _SAVED_EVENT:
        self.cache_saved_seconds += duration

  def _on_event(self, event: str, *_, **__):  # JAX's (event, **metadata)
    with self._lock:
      if event == _HIT_EVENT:
        self.cache_hits += 1
      elif event == _MISS_EVENT:
        self.cache_misses += 1

  TOP_FUNCTIONS = 8
  _API = ("register_event_duration_secs_listener", "register_event_listener",
          "unregister_event_duration_listener", "unregister_event_listener")

  def __enter__(self):
    # a JAX without the unregistering half of the API counts nothing (summary() is {}), rather than
    # leave listeners behind
    self.available = all(hasattr(jax.monitoring, name) for name in self._API)
    if self.available:
      jax.monitoring.register_event_duration_secs_listener(self._on_duration)
      jax.monitoring.register_event_listener(self._on_event)
    return self

  def __exit__(self, *exc):
    if self.available:
      jax.monitoring.unregister_event_duration_listener(self._on_duration)
      jax.monitoring.unregister_event_listener(self._on_event)
    return False

  def summary(self) -> dict:
    if not getattr(self, "available", False):
      return {}
    with self._lock:
      return {"compile_seconds": round(self.compile_seconds, 2), "trace_seconds": round(self.trace_seconds, 2),
              "programs": self.programs, "cache_hits": self.cache_hits, "cache_misses": self.cache_misses,
              "cache_saved_seconds": round(self.cache_saved_seconds, 2),
              "slowest": [{"fun": f, "programs": n, "seconds": round(t, 2)} for f, (n, t) in
                          sorted(self.by_function.items(), key=lambda kv: -kv[1][1])[:self.TOP_FUNCTIONS]]}
