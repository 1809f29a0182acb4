"""profiling.py: HLO instructions classified as the hand-read HLO says, and a real CPU trace summed per
instruction as a brute-force pass over the raw trace events sums it."""

import gzip
import json
import os

import jax
import jax.numpy as jnp
import pytest

from wmdagger_jax import profiling

# A hand-written module in the shape XLA prints (GPU names): each instruction's expected kind in KIND.
HLO = """HloModule jit_step, is_scheduled=true, entry_computation_layout={(f32[8,8]{1,0})->f32[8,8]{1,0}}

%fused_dot (p0: bf16[8,8], p1: bf16[8,8]) -> bf16[8,8] {
  %p0 = bf16[8,8]{1,0} parameter(0)
  %p1 = bf16[8,8]{1,0} parameter(1)
  ROOT %dot.1 = bf16[8,8]{1,0} dot(%p0, %p1), lhs_contracting_dims={1}, rhs_contracting_dims={0}
}

%add (a: f32[], b: f32[]) -> f32[] {
  %a = f32[] parameter(0)
  %b = f32[] parameter(1)
  ROOT %sum = f32[] add(%a, %b)
}

%fused_norm (p0.2: f32[8,8]) -> f32[8] {
  %p0.2 = f32[8,8]{1,0} parameter(0)
  %c = f32[] constant(0)
  %sq = f32[8,8]{1,0} multiply(%p0.2, %p0.2)
  ROOT %r = f32[8]{0} reduce(%sq, %c), dimensions={1}, to_apply=%add
}

%fused_t (p0.3: f32[8,8]) -> f32[8,8] {
  %p0.3 = f32[8,8]{1,0} parameter(0)
  ROOT %t.1 = f32[8,8]{0,1} transpose(%p0.3), dimensions={1,0}
}

%fused_gelu (p0.4: f32[8,8]) -> f32[8,8] {
  %p0.4 = f32[8,8]{1,0} parameter(0)
  ROOT %tanh.1 = f32[8,8]{1,0} tanh(%p0.4)
}

%body (s: f32[8,8]) -> f32[8,8] {
  %s = f32[8,8]{1,0} parameter(0)
  ROOT %n = f32[8,8]{1,0} negate(%s)
}

%cond (s.1: f32[8,8]) -> pred[] {
  %s.1 = f32[8,8]{1,0} parameter(0)
  ROOT %k = pred[] constant(false)
}

ENTRY %main.9 (x: f32[8,8]) -> f32[8,8] {
  %x = f32[8,8]{1,0} parameter(0)
  %convert.1 = bf16[8,8]{1,0} convert(%x)
  %gemm_fusion = bf16[8,8]{1,0} fusion(%convert.1, %convert.1), kind=kCustom, calls=%fused_dot, backend_config={"fusion_backend_config":{"kind":"__triton_gemm"}}
  %loop_dot = bf16[8,8]{1,0} fusion(%convert.1, %convert.1), kind=kLoop, calls=%fused_dot, metadata={op_name="jit(step)/dot_general"}
  %cublas-gemm.3 = (bf16[8,8]{1,0}, s8[0]{0}) custom-call(%convert.1, %convert.1), custom_call_target="__cublas$gemm"
  %fmha.2 = (bf16[8,8]{1,0}, u8[0]{0}) custom-call(%convert.1, %convert.1, %convert.1), custom_call_target="__cudnn$fmhaSoftmax"
  %conv.4 = (f32[8,8]{1,0}, u8[0]{0}) custom-call(%x, %x), custom_call_target="__cudnn$convForward"
  %input_reduce_fusion = f32[8]{0} fusion(%x), kind=kInput, calls=%fused_norm
  %transpose_fusion = f32[8,8]{0,1} fusion(%x), kind=kLoop, calls=%fused_t
  %loop_tanh_fusion = f32[8,8]{1,0} fusion(%x), kind=kLoop, calls=%fused_gelu
  %copy.7 = f32[8,8]{0,1} copy(%x)
  %all-reduce.1 = f32[8,8]{1,0} all-reduce(%x), replica_groups={}, to_apply=%add
  %while.2 = f32[8,8]{1,0} while(%x), condition=%cond, body=%body
  ROOT %out = f32[8,8]{1,0} add(%x, %while.2)
}
"""

KIND = {"gemm_fusion": "matmul", "loop_dot": "matmul", "cublas-gemm.3": "matmul", "fmha.2": "attention",
        "conv.4": "convolution", "input_reduce_fusion": "reduction", "transpose_fusion": "layout",
        "loop_tanh_fusion": "elementwise", "copy.7": "layout", "all-reduce.1": "collective", "while.2": "control",
        "out": "elementwise", "convert.1": "elementwise", "x": "layout"}


def test_classify_matches_the_hand_read_hlo():
  insts = profiling.parse_hlo(HLO)
  assert profiling.module_name(HLO) == "jit_step"
  assert insts["cublas-gemm.3"]["opcode"] == "custom-call"  # a tuple result type skipped right
  assert insts["loop_dot"]["op_name"] == "jit(step)/dot_general"
  assert set(insts["while.2"]["children"]) == {"s.1", "k", "s", "n"}  # the condition's and the body's
  assert {name: profiling.classify(name, insts) for name in KIND} == KIND


def test_summarize_counts_kinds_leaving_control_out():
  insts = profiling.parse_hlo(HLO)
  # two steps: the matmul 3 us and the norm 1 us each step, one while event (its children counted apart)
  ev = [("gemm_fusion", 0.0, 3.0), ("input_reduce_fusion", 3.0, 1.0), ("while.2", 4.0, 50.0),
        ("gemm_fusion", 10.0, 3.0), ("input_reduce_fusion", 12.0, 1.0)]  # the second norm overlaps the matmul
  s = profiling.summarize(ev, insts, steps=2, wall_s=20e-6)
  assert s["counted_ms_per_step"] == pytest.approx(4e-3)
  assert s["ms_per_step"]["matmul"] == pytest.approx(3e-3) and s["ms_per_step"]["reduction"] == pytest.approx(1e-3)
  assert s["share"]["matmul"] == pytest.approx(0.75)
  assert s["busy_fraction"] == pytest.approx((4 + 3) / 20)  # the union: [0, 4) and [10, 13)
  assert [o["op"] for o in s["slowest"]] == ["gemm_fusion", "input_reduce_fusion"]
  assert {k: [o["op"] for o in v] for k, v in s["slowest_by_kind"].items()} == {
      "matmul": ["gemm_fusion"], "reduction": ["input_reduce_fusion"]}  # kinds with no time are left out


def test_profile_of_a_cpu_program_sums_the_raw_trace(tmp_path):
  def f(x, w):
    return jnp.tanh(x @ w @ w).sum() + jax.nn.logsumexp(x, axis=-1).sum()

  # [128, 1024] @ [1024, 1024]: the products are 0.83 of the time unloaded (at [384, 384] they were 0.55-0.65
  # against the suite's -O0 elementwise code, and 0.39 once on a loaded CI host)
  x, w = jnp.ones((128, 1024)), jnp.full((1024, 1024), 1e-3)
  compiled = jax.jit(jax.grad(f)).lower(x, w).compile()
  s = profiling.profile(compiled, lambda: compiled(x, w), steps=3, trace_dir=str(tmp_path))
  # brute force: every complete event of this module that names an HLO op, summed by hand
  raw = json.load(gzip.open(profiling.latest_trace(str(tmp_path)), "rt"))["traceEvents"]
  mine = [e for e in raw if e.get("ph") == "X" and (e.get("args") or {}).get("hlo_module") == "jit_f"]
  assert mine, "the CPU trace carries no per-instruction events"
  insts = profiling.parse_hlo(compiled.as_text())
  total = sum(e["dur"] for e in mine if profiling.classify(e["args"]["hlo_op"], insts) != "control")
  assert s["counted_ms_per_step"] == pytest.approx(total / 1e3 / 3)
  assert s["share"]["matmul"] > 0.5  # the products forward and backward, against cheap elementwise work
  assert sum(s["share"].values()) == pytest.approx(1.0)
  assert 0.0 < s["busy_fraction"] <= 1.0


def test_profile_refuses_bad_input(tmp_path):
  with pytest.raises(FileNotFoundError, match="perfetto_trace"):
    profiling.latest_trace(str(tmp_path))
  with pytest.raises(ValueError, match="HloModule"):
    profiling.module_name("ENTRY %main {}")
  compiled = jax.jit(jnp.sin).lower(jnp.ones(3)).compile()
  with pytest.raises(ValueError, match="steps=0"):
    profiling.profile(compiled, lambda: compiled(jnp.ones(3)), steps=0, trace_dir=str(tmp_path))


def _write_trace(path, events):
  path.parent.mkdir(parents=True)
  with gzip.open(path, "wt") as f:
    json.dump({"traceEvents": events}, f)


def test_op_events_reads_a_gpu_shaped_trace(tmp_path):
  """A trace laid out as a GPU's: the device's stream events carry hlo_op / hlo_module; its derived
  lines ("XLA Modules", "XLA Ops") repeat the same time and must not be counted twice; host events and
  another module's kernels are left out."""
  meta = [{"ph": "M", "name": "process_name", "pid": 1, "args": {"name": "/host:CPU"}},
          {"ph": "M", "name": "process_name", "pid": 2, "args": {"name": "/device:GPU:0"}},
          {"ph": "M", "name": "thread_name", "pid": 2, "tid": 10, "args": {"name": "Stream #13(Compute)"}},
          {"ph": "M", "name": "thread_name", "pid": 2, "tid": 11, "args": {"name": "XLA Modules"}},
          {"ph": "M", "name": "thread_name", "pid": 2, "tid": 12, "args": {"name": "XLA Ops"}}]
  k = lambda op, ts, dur, mod="jit_step": {"ph": "X", "pid": 2, "tid": 10, "name": "sm90_gemm", "ts": ts,  # noqa: E731
                                           "dur": dur, "args": {"hlo_op": op, "hlo_module": mod}}
  derived = [{"ph": "X", "pid": 2, "tid": 11, "name": "jit_step(7)", "ts": 0, "dur": 9},
             {"ph": "X", "pid": 2, "tid": 12, "name": "gemm_fusion", "ts": 0, "dur": 5}]
  host = [{"ph": "X", "pid": 1, "tid": 1, "name": "x", "ts": 0, "dur": 99,
           "args": {"hlo_op": "gemm_fusion", "hlo_module": "jit_step"}}]
  path = tmp_path / "a" / "plugins" / "profile" / "r1" / "perfetto_trace.json.gz"
  _write_trace(path, meta + derived + host + [k("gemm_fusion", 0, 5), k("copy.7", 6, 2), k("other", 8, 4, "jit_f")])
  assert profiling.latest_trace(str(tmp_path / "a")) == str(path)
  assert profiling.op_events(str(path), "jit_step") == ("kernels", [("gemm_fusion", 0.0, 5.0), ("copy.7", 6.0, 2.0)])
  # no kernel names its op: the derived "XLA Ops" line, kept where the op is the module's
  path2 = tmp_path / "b" / "plugins" / "profile" / "r1" / "perfetto_trace.json.gz"
  _write_trace(path2, meta + derived + [{"ph": "X", "pid": 2, "tid": 12, "name": "foreign", "ts": 5, "dur": 1}])
  assert profiling.op_events(str(path2), "jit_step", names={"gemm_fusion"}) == ("xla_ops", [("gemm_fusion", 0.0, 5.0)])


def test_command_buffers_are_opaque_and_expose_kernels_sets_the_flag_once(monkeypatch):
  """A GPU command buffer (one event for many kernels, no instruction of that name in the HLO) is
  counted as "opaque", not as elementwise work; expose_kernels adds XLA's flag before the backends
  start, never twice, never over the caller's own setting, and not once they have started."""
  insts = profiling.parse_hlo(HLO)
  s = profiling.summarize([("command_buffer_30", 0.0, 9.0), ("gemm_fusion", 9.0, 1.0)], insts, steps=1,
                          wall_s=10e-6)
  assert s["ms_per_step"]["opaque"] == pytest.approx(9e-3) and s["ms_per_step"]["elementwise"] == 0.0
  assert s["share"]["opaque"] == pytest.approx(0.9)
  monkeypatch.setattr(profiling.parallel, "backends_started", lambda: False)
  monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_foo=1")
  assert profiling.expose_kernels() and profiling.expose_kernels()
  assert os.environ["XLA_FLAGS"] == "--xla_cpu_foo=1 " + profiling.KERNELS_FLAG
  monkeypatch.setenv("XLA_FLAGS", "--xla_gpu_enable_command_buffer=FUSION")  # the caller's choice stays
  assert profiling.expose_kernels() and os.environ["XLA_FLAGS"] == "--xla_gpu_enable_command_buffer=FUSION"
  monkeypatch.setattr(profiling.parallel, "backends_started", lambda: True)
  monkeypatch.delenv("XLA_FLAGS")
  assert not profiling.expose_kernels() and "XLA_FLAGS" not in os.environ


def test_compile_stats_counts_each_new_program_once_nested_and_from_the_cache(tmp_path):
  """profiling.compile_stats against a count by hand: a fresh jitted function on three shapes (numpy
  inputs, so nothing else compiles) is three programs, a repeated shape none; an inner block counts its
  own programs, the outer block those too; with a persistent cache, a program compiled again after
  jax.clear_caches() is one cache hit."""
  import numpy as np
  f = jax.jit(lambda x: jnp.tanh(x) @ x.T + 3.0)
  with profiling.compile_stats() as outer:
    for n in (3, 4, 5):
      f(np.ones((n, n), np.float32)).block_until_ready()
    f(np.ones((3, 3), np.float32)).block_until_ready()  # compiled already
    with profiling.compile_stats() as inner:
      f(np.ones((6, 6), np.float32)).block_until_ready()
  assert outer.summary()["programs"] == 4 and inner.summary()["programs"] == 1
  # per function: the lambda's four programs, named as JAX names the jitted function
  (top,) = [e for e in outer.summary()["slowest"] if e["programs"] == 4]
  assert "lambda" in top["fun"] and 0 < top["seconds"] <= outer.summary()["compile_seconds"] + 0.01
  assert sum(e["programs"] for e in outer.summary()["slowest"]) == 4
  assert outer.summary()["compile_seconds"] >= inner.summary()["compile_seconds"] > 0
  with profiling.compile_stats() as after:  # listeners gone: the closed blocks no longer count
    f(np.ones((7, 7), np.float32)).block_until_ready()
  assert outer.summary()["programs"] == 4 and after.summary()["programs"] == 1

  keys = ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs",
          "jax_persistent_cache_min_entry_size_bytes")
  saved = {k: getattr(jax.config, k) for k in keys}
  from jax.experimental.compilation_cache import compilation_cache as cc
  try:
    cc.reset_cache()
    jax.config.update("jax_compilation_cache_dir", str(tmp_path / "cache"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    g = lambda x: jnp.cos(x) * 2.5 - x  # noqa: E731
    x = np.ones((9, 2), np.float32)
    with profiling.compile_stats() as cold:
      jax.jit(g)(x).block_until_ready()
    jax.clear_caches()
    with profiling.compile_stats() as warm:
      jax.jit(g)(x).block_until_ready()
    assert cold.summary()["cache_hits"] == 0 and cold.summary()["cache_misses"] == 1
    assert warm.summary()["cache_hits"] == 1 and warm.summary()["programs"] == 1
  finally:
    cc.reset_cache()
    for k, v in saved.items():
      jax.config.update(k, v)
