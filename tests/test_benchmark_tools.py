"""The HLO kernel counter of the benchmarks (benchmarks/_hlo.py): golden counts on fixed HLO text."""

import pathlib
import sys

import jax
import jax.numpy as jnp
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "benchmarks"))
import _hlo  # noqa: E402

# A GPU-style compiled module: an 80-step loop whose body holds two fusions, a cuBLAS call, a
# copy, bookkeeping, and a conditional of one or two kernels; the while carries the
# `control-predecessors` attribute GPU schedules add after `body=`.
MODULE = """HloModule jit_f, is_scheduled=true

%fused_a (p: f32[4]) -> f32[4] {
  %p = f32[4]{0} parameter(0)
  ROOT %n = f32[4]{0} negate(%p)
}

%branch_small (x: (f32[4])) -> (f32[4]) {
  %x = (f32[4]{0}) parameter(0)
  %g = f32[4]{0} get-tuple-element(%x), index=0
  %f = f32[4]{0} fusion(%g), kind=kLoop, calls=%fused_a
  ROOT %t = (f32[4]{0}) tuple(%f)
}

%branch_big (y: (f32[4])) -> (f32[4]) {
  %y = (f32[4]{0}) parameter(0)
  %g2 = f32[4]{0} get-tuple-element(%y), index=0
  %f1 = f32[4]{0} fusion(%g2), kind=kLoop, calls=%fused_a
  %f2 = f32[4]{0} fusion(%f1), kind=kLoop, calls=%fused_a
  ROOT %t2 = (f32[4]{0}) tuple(%f2)
}

%body (c: (s32[], f32[4])) -> (s32[], f32[4]) {
  %c = (s32[], f32[4]{0}) parameter(0)
  %i = s32[] get-tuple-element(%c), index=0
  %v = f32[4]{0} get-tuple-element(%c), index=1
  %k = f32[] constant(1)
  %a = f32[4]{0} fusion(%v), kind=kLoop, calls=%fused_a, metadata={op_name="jit(f)/while/body/neg"}
  %m = f32[4]{0} custom-call(%a), custom_call_target="__cublas$gemm"
  %cp = f32[4]{0} copy(%m)
  %b = f32[4]{0} bitcast(%cp)
  %pred = s32[] constant(0)
  %tu = (f32[4]{0}) tuple(%b)
  %cond = (f32[4]{0}) conditional(%pred, %tu, %tu), branch_computations={%branch_small, %branch_big}
  %o = f32[4]{0} get-tuple-element(%cond), index=0
  %z = f32[4]{0} fusion(%o), kind=kLoop, calls=%fused_a
  ROOT %r = (s32[], f32[4]{0}) tuple(%i, %z)
}

%condition (d: (s32[], f32[4])) -> pred[] {
  %d = (s32[], f32[4]{0}) parameter(0)
  %j = s32[] get-tuple-element(%d), index=0
  %lim = s32[] constant(80)
  ROOT %lt = pred[] compare(%j, %lim), direction=LT
}

ENTRY %main (arg: f32[4]) -> f32[4] {
  %arg = f32[4]{0} parameter(0)
  %zero = s32[] constant(0)
  %init = (s32[], f32[4]{0}) tuple(%zero, %arg)
  %w = (s32[], f32[4]{0}) while(%init), condition=%condition, body=%body, control-predecessors={%init}, backend_config={"known_trip_count":{"n":"80"}}
  ROOT %out = f32[4]{0} get-tuple-element(%w), index=1
}
"""


def test_kernel_counts_of_a_fixed_module():
    # Body: fusion, custom-call, copy, the conditional (1) + its larger branch (2), fusion = 7;
    # the condition's compare = 1. So 8 per iteration, 640 for the program.
    assert _hlo.loop_kernels(MODULE, 80) == 8
    assert _hlo.loop_kernels(MODULE, 79) == 0
    assert _hlo.entry_kernels(MODULE) == 640
    # The listing walks the body, every branch of the conditional included (1 + 2 fusions).
    listing = _hlo.loop_listing(MODULE, 80)
    assert [kind for kind, _, _ in listing] == [
        "fusion:kLoop", "custom-call", "copy", "fusion:kLoop", "fusion:kLoop", "fusion:kLoop", "fusion:kLoop"]
    assert listing[0][2] == "jit(f)/while/body/neg"


def test_a_compiled_scan_has_a_loop_of_its_length():
    def f(x):
        return jax.lax.scan(lambda c, _: (jnp.tanh(c) * 2.0 + 1.0, jnp.sum(c)), x, None, length=37)

    text = jax.jit(f).lower(jnp.ones(8)).compile().as_text()
    assert _hlo.loop_kernels(text, 37) >= 1
    assert _hlo.loop_kernels(text, 38) == 0


def test_bad_text_is_refused():
    with pytest.raises(ValueError, match="no HLO computations"):
        _hlo.parse_computations("not an HLO module")


# Two independent chains in one loop body (a1 -> a2 -> a3 and b1 -> b2), joined by j.
PARALLEL = """HloModule jit_g, is_scheduled=true

%fused_b (p: f32[4], q: f32[4]) -> f32[4] {
  %p = f32[4]{0} parameter(0)
  %q = f32[4]{0} parameter(1)
  ROOT %s = f32[4]{0} add(%p, %q)
}

%body (c: (s32[], f32[4], f32[4])) -> (s32[], f32[4], f32[4]) {
  %c = (s32[], f32[4]{0}, f32[4]{0}) parameter(0)
  %i = s32[] get-tuple-element(%c), index=0
  %u = f32[4]{0} get-tuple-element(%c), index=1
  %v = f32[4]{0} get-tuple-element(%c), index=2
  %a1 = f32[4]{0} fusion(%u, %u), kind=kLoop, calls=%fused_b, metadata={op_name="update/a1"}
  %a2 = f32[4]{0} fusion(%a1, %a1), kind=kLoop, calls=%fused_b, metadata={op_name="update/a2"}
  %a3 = f32[4]{0} fusion(%a2, %a2), kind=kLoop, calls=%fused_b, metadata={op_name="update/a3"}
  %b1 = f32[4]{0} fusion(%v, %v), kind=kLoop, calls=%fused_b, metadata={op_name="acting/b1"}
  %b2 = f32[4]{0} fusion(%b1, %b1), kind=kLoop, calls=%fused_b, metadata={op_name="acting/b2"}
  %j = f32[4]{0} fusion(%a3, %b2), kind=kLoop, calls=%fused_b, metadata={op_name="join"}
  ROOT %r = (s32[], f32[4]{0}, f32[4]{0}) tuple(%i, %j, %b2)
}

%condition (d: (s32[], f32[4], f32[4])) -> pred[] {
  %d = (s32[], f32[4]{0}, f32[4]{0}) parameter(0)
  %k = s32[] get-tuple-element(%d), index=0
  %lim = s32[] constant(80)
  ROOT %lt = pred[] compare(%k, %lim), direction=LT
}

ENTRY %main (x: f32[4]) -> f32[4] {
  %x = f32[4]{0} parameter(0)
  %zero = s32[] constant(0)
  %init = (s32[], f32[4]{0}, f32[4]{0}) tuple(%zero, %x, %x)
  %w = (s32[], f32[4]{0}, f32[4]{0}) while(%init), condition=%condition, body=%body, backend_config={"known_trip_count":{"n":"80"}}
  ROOT %out = f32[4]{0} get-tuple-element(%w), index=1
}
"""


def test_critical_path_of_fixed_modules():
    # Independent chains overlap: the longest is a1, a2, a3, j (4 of the body's 6 kernels).
    assert _hlo.loop_kernels(PARALLEL, 80) == 7  # 6 fusions + the condition's compare
    length, chain = _hlo.critical_path(PARALLEL, 80)
    assert length == 4
    assert [name for name, _ in chain] == ["a1", "a2", "a3", "j"]
    assert chain[0][1] == "update/a1"
    # A control predecessor is an edge too: b1 after a3 puts every kernel on one chain.
    ordered = PARALLEL.replace('calls=%fused_b, metadata={op_name="acting/b1"}',
                               'calls=%fused_b, control-predecessors={%a3}, metadata={op_name="acting/b1"}')
    length, chain = _hlo.critical_path(ordered, 80)
    assert length == 6 and [name for name, _ in chain] == ["a1", "a2", "a3", "b1", "b2", "j"]
    # A serial body: fusion, cuBLAS call, copy, the conditional (1 + its larger branch, 2), fusion.
    length, chain = _hlo.critical_path(MODULE, 80)
    assert length == 7
    assert [name for name, _ in chain] == ["a", "m", "cp", "cond", "z"]
    assert _hlo.critical_path(MODULE, 79) == (0, [])


def test_critical_path_weighted_by_a_profile():
    # The kernel count's longest chain (a1, a2, a3, j) is not the longest in time when b1 is slow:
    # b1 10 us + b2 + j beats the a-chain's 1 us kernels.
    by_name = {"a1": (1.0, 1.0), "a2": (1.0, 1.0), "a3": (2.0, 2.0), "b1": (1.0, 10.0), "b2": (0.5, 1.0),
               "memcpy32_post": (2.0, 3.0)}
    cost = _hlo.profile_cost(by_name)
    length, chain = _hlo.critical_path(PARALLEL, 80, cost)
    assert [name for name, _ in chain] == ["b1", "b2", "j"]
    # j is missing from the profile: the median of the per-launch means (1, 1, 1, 10, 2, 1.5) -> 1.5.
    assert length == pytest.approx(10.0 + 2.0 + 1.5)
    # Costs of 1 reproduce the kernel count; a copy not in the trace costs the memcpys' mean.
    assert _hlo.critical_path(PARALLEL, 80, lambda *_: 1.0)[0] == 4
    assert cost("cp", "copy", "") == 1.5
    # A Pallas call's kernel is named by its op_name; a fusion by its name, `.` as `_`.
    rest = 'custom_call_target="__gpu$xla.gpu.triton", metadata={op_name="jit(f)/while/body/arm_step/pallas_call"}'
    assert _hlo.trace_name("pallas_call.30", "custom-call", rest) == "arm_step"
    assert _hlo.trace_name("fusion.1692", "fusion", "") == "fusion_1692"
    # Fusions XLA compiled once share the trace name of one of them (`deduplicated_name`).
    twins = PARALLEL.replace('metadata={op_name="acting/b2"}', 'metadata={op_name="acting/b2" deduplicated_name="a2"}')
    twins = twins.replace('metadata={op_name="update/a2"}', 'metadata={op_name="update/a2" deduplicated_name="a2"}')
    shared = _hlo.profile_cost({"a2": (2.0, 8.0)}, twins)
    b2_rest = next(rest for inst, _, rest in _hlo.parse_computations(twins)["body"] if inst == "b2")
    assert shared("b2", "fusion", b2_rest) == 4.0
    with pytest.raises(ValueError, match="no kernels"):
        _hlo.profile_cost({})


def test_profile_summary_of_a_gpu_trace():
    import _profile  # benchmarks/, on the path as for _hlo

    meta = [{"ph": "M", "name": "process_name", "pid": 1, "args": {"name": "/host:CPU"}},
            {"ph": "M", "name": "process_name", "pid": 2, "args": {"name": "/device:GPU:0"}},
            {"ph": "M", "name": "thread_name", "pid": 2, "tid": 7, "args": {"name": "Stream #7(compute)"}},
            {"ph": "M", "name": "thread_name", "pid": 2, "tid": 8, "args": {"name": "Stream #8(compute)"}},
            {"ph": "M", "name": "thread_name", "pid": 2, "tid": 9, "args": {"name": "XLA Modules"}}]
    kernel = lambda tid, ts, dur, name: {"ph": "X", "pid": 2, "tid": tid, "ts": ts, "dur": dur, "name": name}  # noqa: E731
    events = meta + [
        kernel(7, 0.0, 2.0, "gemm"), kernel(8, 1.0, 2.0, "reduce"),  # overlapping: busy 3 of summed 4
        kernel(7, 10.0, 1.0, "gemm"),  # after 7 us idle
        kernel(9, 0.0, 11.0, "jit_step"),  # the module's own track: not a kernel
        {"ph": "X", "pid": 1, "tid": 1, "ts": 0.0, "dur": 50.0, "name": "host work"}]
    summary = _profile.summarize({"traceEvents": events}, steps=2)
    assert summary["kernels"] == 3 and summary["kernels_per_step"] == 1.5
    assert summary["summed_us_per_step"] == 2.5 and summary["busy_us_per_step"] == 2.0
    assert summary["span_us_per_step"] == 5.5
    assert summary["top"][0] == ("gemm", 1.0, 1.5)
    assert summary["by_name"] == {"gemm": (1.0, 1.5), "reduce": (0.5, 1.0)}
    assert "idle 64%" in _profile.format_summary(summary)
    assert _profile.summarize({"traceEvents": meta[:1]}, steps=1)["kernels"] == 0


def test_kernel_profile_actor_cut_variants_compute_the_same():
    # benchmarks/kernel_profile.py times the actor kernel's parts with the critic's operands
    # moved around (a loaded action aside): each variant must compute what the plain one does,
    # or its GPU time compares nothing. In Pallas' interpreter, 2 seeds, 2 calls.
    import dataclasses

    import kernel_profile
    import numpy as np
    import update_throughput

    _, networks, state, data, _, _ = update_throughput.setup(2, 2, 32)
    networks = dataclasses.replace(networks, fused=dataclasses.replace(networks.fused, num_warps=4))
    for cut in (1, 2):
        plain = jax.jit(jax.vmap(kernel_profile.actor_cut_run(networks, 16, True, cut, True)))(state, data)
        assert np.all(np.isfinite(plain)) and not np.allclose(plain, 0.0)
        for variant in ({"through_memory": True}, {"no_transposes": True}, {"reload": False}):
            kwargs = {"reload": variant.pop("reload", True)}
            got = jax.jit(jax.vmap(kernel_profile.actor_cut_run(networks, 16, kwargs["reload"], cut, True,
                                                                **variant)))(state, data)
            np.testing.assert_allclose(got, plain, rtol=1e-5, err_msg=f"cut {cut}, {variant}")


def test_triton_ir_of_the_two_update_kernels():
    # benchmarks/triton_ir.py backs RESULTS.md's reading of the H100 profile: the actor
    # kernel's critic forward pass is, op for op, a pass the critic kernel also makes.
    import triton_ir

    modules = triton_ir.kernel_modules(16)
    assert set(modules) == {"ddpg_critic_rows", "ddpg_actor_rows"}
    actor, critic = (triton_ir.normalized(modules[k]) for k in ("ddpg_actor_rows", "ddpg_critic_rows"))
    block = triton_ir.critic_forward_block(actor)
    assert sum("tt.dot" in line for line in block) == 4  # x, action, hidden, output layers
    assert triton_ir.contains(critic, block)
    assert not triton_ir.contains(critic, actor[-120:-20])  # the actor's own backward pass is its own


def test_kernel_sources_from_the_modules_stack_frames():
    # JAX writes its source tables after the computations; `--sources` names each kernel's line.
    tables = """
FileNames
1 "/repo/arbjax/ddpg.py"
2 "/site-packages/flax/linen/linear.py"

FunctionNames
1 "update"
2 "Dense.__call__"

FileLocations
1 {file_name_id=1 function_name_id=1 line=42 end_line=42 column=3 end_column=9}
2 {file_name_id=2 function_name_id=2 line=287 end_line=287 column=1 end_column=5}

StackFrames
1 {file_location_id=1 parent_frame_id=1}
2 {file_location_id=2 parent_frame_id=2}
"""
    text = MODULE.replace('op_name="jit(f)/while/body/neg"', 'op_name="jit(f)/while/body/neg" stack_frame_id=2')
    text = text.replace("%z = f32[4]{0} fusion(%o), kind=kLoop, calls=%fused_a",
                        "%z = f32[4]{0} fusion(%o), kind=kLoop, calls=%fused_a, metadata={stack_frame_id=1}")
    text += tables
    assert _hlo.stack_frames(text) == {1: "arbjax/ddpg.py:42 update", 2: "linen/linear.py:287 Dense.__call__"}
    sources = _hlo.loop_sources(text, 80)
    assert len(sources) == len(_hlo.loop_listing(text, 80)) == 7
    assert sources[0] == "linen/linear.py:287 Dense.__call__" and sources[-1] == "arbjax/ddpg.py:42 update"
    assert sources[1] == ""  # the cuBLAS call names no frame
    assert _hlo.stack_frames(MODULE) == {}  # no tables: no frames


def test_aot_kernels_compiles_for_an_h100_or_names_the_plugin_it_needs():
    # benchmarks/aot_kernels.py counts an H100 program's kernels on a machine with no GPU. With
    # JAX's CUDA plugin installed it compiles a small loop for the H100 target (its fusion, the
    # loop's compare and counter: 3 kernels an iteration with jax 0.10.2); without it, it says
    # which plugin to install. A
    # fresh interpreter: the plugin must be set up before JAX first loads its backends.
    import importlib.util
    import subprocess

    script = ("import aot_kernels, jax, jax.numpy as jnp, _hlo\n"
              "t = aot_kernels.h100_sharding()\n"
              "x = aot_kernels.on_target(jax.ShapeDtypeStruct((12, 128), jnp.float32), t)\n"
              "f = lambda x: jax.lax.scan(lambda c, _: (jnp.tanh(c) * 2.0, None), x, None, length=80)[0]\n"
              "c = jax.jit(f).lower(x).compile()\n"
              "print('KERNELS', _hlo.loop_kernels(c.as_text(), 80), c.as_text().count('fusion('))\n")
    bench = pathlib.Path(__file__).resolve().parents[1] / "benchmarks"
    run = subprocess.run([sys.executable, "-c", script], cwd=bench, capture_output=True, text=True, timeout=600,
                         env={**__import__("os").environ, "PYTHONPATH": str(bench.parent)})
    has_plugin = any(importlib.util.find_spec(f"jax_plugins.xla_cuda{v}") for v in (12, 13)) \
        if importlib.util.find_spec("jax_plugins") else False
    if has_plugin:
        assert run.returncode == 0, run.stderr[-3000:]
        line = [x for x in run.stdout.splitlines() if x.startswith("KERNELS")][0]
        assert 1 <= int(line.split()[1]) <= 4 and int(line.split()[2]) >= 1, line
    else:
        assert run.returncode != 0
        assert "jax-cuda13-plugin==" in run.stderr and jax.__version__ in run.stderr, run.stderr[-2000:]


def test_ptxas_report_is_read_per_entry():
    # benchmarks/aot_ptxas.py reads `ptxas -v` (CUDA 13.0's wording) for one entry of several.
    import aot_ptxas

    text = """ptxas info    : 0 bytes gmem
ptxas info    : Compiling entry function 'ddpg_critic_rows' for 'sm_90a'
ptxas info    : Function properties for ddpg_critic_rows
    568 bytes stack frame, 560 bytes spill stores, 560 bytes spill loads
ptxas info    : Used 255 registers, used 1 barriers, 568 bytes cumulative stack size
ptxas info    : Compiling entry function 'ddpg_actor_rows' for 'sm_90a'
ptxas info    : Function properties for ddpg_actor_rows
    11880 bytes stack frame, 23468 bytes spill stores, 26100 bytes spill loads
ptxas info    : Used 32 registers, used 1 barriers, 11880 bytes cumulative stack size
"""
    assert aot_ptxas.parse_report(text, "ddpg_actor_rows") == {
        "registers": 32, "stack": 11880, "spill_stores": 23468, "spill_loads": 26100}
    assert aot_ptxas.parse_report(text, "ddpg_critic_rows")["registers"] == 255
    with pytest.raises(RuntimeError, match="no entry 'mlp_forward'"):
        aot_ptxas.parse_report(text, "mlp_forward")


def test_step_breakdowns_critical_path_report():
    import step_breakdown  # benchmarks/, on the path as for _hlo

    def f(x):
        return jax.lax.scan(lambda c, _: (jnp.tanh(c) * 2.0 + jnp.sum(c), None), x, None, length=80)[0]

    text = jax.jit(f).lower(jnp.ones(8)).compile().as_text()
    report = step_breakdown.critical_path_report(text, 80, {"by_name": {"x": (1.0, 2.0)}, "busy_us_per_step": 3.0})
    # Every kernel of the loop is missing from this profile: each at the median launch, 2 us.
    length, chain = _hlo.critical_path(text, 80)
    assert report.startswith(f"critical path weighted by the profile: {2.0 * length:.1f} us per iteration over "
                             f"{len(chain)} kernels")
    assert step_breakdown.critical_path_report(text, 80, {"kernels": 0}) == "critical path: no kernels in the profile"


def test_aot_compile_options_are_checked_before_compiling(capsys):
    # benchmarks/aot_compile.py compiles the main job's programs for an H100 (minutes each), so a
    # bad option must stop it at once, naming the value.
    import aot_compile

    args = aot_compile.parse_args([])
    assert (args.preset, args.programs, args.flags) == ("paper", ["init", "chunk"], ["off", "on"])
    assert aot_compile.FLAGS["on"] == {"fused_update": "on", "fused_step": "on"}
    for bad in (["--programs", "train"], ["--flags", "fused"], ["--preset", "huge"]):
        with pytest.raises(SystemExit):
            aot_compile.parse_args(bad)
        assert repr(bad[1]) in capsys.readouterr().err
