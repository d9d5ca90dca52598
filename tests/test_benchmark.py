"""`ddeval benchmark` with known answers: a model that sleeps a known time per module shows the warm-up dropped and
each timed iteration counted once, its per-module times add up to the frame with the reported remainder, repeated
calls get one row each; the span bookkeeping, the synthetic cameras, the fp32 deformable sampling under autocast,
the CLI's errors and files."""
import json
import math
import time

import pytest
import torch
from torch import nn

from ddeval.cli import main
from ddeval.engine.bench_frames import camera_projections, synthetic_stream
from ddeval.engine.benchmark import Settings, benchmark_model, summarise
from ddeval.interfaces import DrivingModel, InputSpec, PlanOutput, Prediction
from ddeval.profiling import Clock, SpanRecorder, per_iteration_totals, section

MS = 1e-3
WARMUP, ITERS = 2, 4
GLUE_MS = 6.0  # slept in the model's own forward, outside every module and section


class Sleeper(nn.Module):
    """Sleeps `base_ms + step_ms * k` on its k-th call (k from 0): the time of every call is known."""

    def __init__(self, base_ms: float, step_ms: float = 0.0):
        super().__init__()
        self.base_ms, self.step_ms, self.calls = base_ms, step_ms, 0

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        time.sleep((self.base_ms + self.step_ms * self.calls) * MS)
        self.calls += 1
        return x


class SleepyPlanner(DrivingModel):
    """`encoder` 20 ms + 20 ms per call so far, `head` 5 ms called twice a frame, a 4 ms "decode" section and
    GLUE_MS of its own."""

    inputs = InputSpec(ego_status=True)
    tasks = ("planning",)

    def __init__(self):
        super().__init__()
        self.encoder, self.head = Sleeper(20.0, 20.0), Sleeper(5.0)
        self.frames = 0

    def reset(self) -> None:
        pass

    def infer(self, batch):
        self.frames += 1
        x = self.head(self.head(self.encoder(batch["ego_status"])))
        with section("decode"):
            time.sleep(4 * MS)
        time.sleep(GLUE_MS * MS)
        return Prediction(plan=PlanOutput(plan=x.new_zeros(x.shape[0], 6, 2)))


def _run(model):
    frames = synthetic_stream(1, (64, 32))
    return benchmark_model(model.eval(), frames, Settings(warmup=WARMUP, iters=ITERS), progress=False)


def _row(result, path):
    return next(r for r in result["rows"] if r["path"] == path)


def test_warmup_is_dropped_and_each_timed_iteration_counted_once():
    model = SleepyPlanner()
    result = _run(model)
    assert model.frames == WARMUP + ITERS and result["timed_iterations"] == ITERS
    enc = _row(result, "frame/encoder")["ms_per_iteration"]
    # call k sleeps 20 + 20 k ms: the timed calls are k = 2..5 (60, 80, 100, 120 ms), once each and in order; the
    # warm-up calls (20, 40 ms) are not among them: a list with a warm-up call, or shifted by one, breaks a lower
    # bound; a double-counted iteration breaks the length (time.sleep only overshoots; the upper bound is loose
    # because a loaded machine may add tens of ms)
    assert len(enc) == ITERS
    assert all(want <= got < want + 200 for got, want in zip(enc, (60, 80, 100, 120)))
    frame = _row(result, "frame")["ms_per_iteration"]
    assert len(frame) == ITERS and all(f > e for f, e in zip(frame, enc))
    assert result["fps"] == pytest.approx(1e3 / result["frame_ms"]["median"])


def test_module_times_add_up_to_the_frame_with_the_reported_remainder():
    result = _run(SleepyPlanner())
    frame = _row(result, "frame")
    children = [r for r in result["rows"] if r["path"].count("/") == 1 and "#" not in r["path"]]
    names = [r["path"] for r in children]
    assert names == ["frame/host-to-device copy", "frame/encoder", "frame/head", "frame/decode",
                     "frame/device-to-host copy", "frame/unattributed"]
    total = sum(r["ms"]["mean"] for r in children)
    assert total == pytest.approx(frame["ms"]["mean"], rel=1e-9)
    assert sum(r["share_of_frame"] for r in children) == pytest.approx(1.0)
    rest = _row(result, "frame/unattributed")["ms"]
    assert GLUE_MS <= rest["median"] < GLUE_MS + 100  # the model's own sleep is what the modules do not cover
    per_iteration = [r["ms_per_iteration"] for r in children]
    assert [sum(v) for v in zip(*per_iteration)] == pytest.approx(frame["ms_per_iteration"], abs=1e-3)
    head = _row(result, "frame/head")
    assert head["calls_per_iter"] == 2 and 10 <= head["ms"]["median"] < 200
    calls = [_row(result, f"frame/head#{k}")["ms_per_iteration"] for k in (1, 2)]
    assert [a + b for a, b in zip(*calls)] == pytest.approx(head["ms_per_iteration"], abs=1e-3)
    assert all(5 <= c < 100 for c in calls[0] + calls[1])
    assert 4 <= _row(result, "frame/decode")["ms"]["median"] < 100


def test_per_iteration_totals_rows_and_nested_remainders():
    spans = [("frame", 10.0), ("frame/a", 3.0), ("frame/a/x", 1.0), ("frame/a/x", 1.5), ("frame/b", 2.0)]
    totals = per_iteration_totals(spans)
    assert totals == {"frame": (10.0, 1), "frame/a": (3.0, 1), "frame/a/x": (2.5, 2), "frame/b": (2.0, 1),
                      "frame/a/x#1": (1.0, 1), "frame/a/x#2": (1.5, 1)}
    rows = {r["path"]: r for r in summarise([totals, totals])}
    assert rows["frame/unattributed"]["ms"]["median"] == pytest.approx(5.0)
    assert rows["frame/a/unattributed"]["ms"]["median"] == pytest.approx(0.5)
    assert "frame/a/x/unattributed" not in rows  # x has no children
    order = list(rows)
    assert order.index("frame/a/x#2") < order.index("frame/a/unattributed") < order.index("frame/b")


def test_span_recorder_nesting_and_mismatch():
    rec = SpanRecorder(Clock(torch.device("cpu")))
    with rec:
        rec.begin()
        with section("outer"):
            with section("inner"):
                pass
        assert [p for p, _ in rec.end()] == ["outer", "outer/inner"]
        rec.begin()
        rec.open("a")
        with pytest.raises(RuntimeError, match="closed while"):
            rec.close("b")
        with pytest.raises(RuntimeError, match="already active"):
            with SpanRecorder(Clock(torch.device("cpu"))):
                pass
    with section("no recorder"):  # a no-op outside a recorder
        pass


def test_synthetic_cameras_look_at_their_yaw():
    w, h = 704, 256
    proj = camera_projections(w, h)
    for cam, yaw in ((0, 0.0), (2, 55.0), (3, 180.0), (5, -110.0)):
        a = math.radians(yaw)
        point = torch.tensor([-10 * math.sin(a), 10 * math.cos(a), 0.0, 1.0])  # 10 m along the camera's view
        uvw = proj[cam] @ point
        assert uvw[2] == pytest.approx(10.0, abs=1e-5)
        assert (uvw[:2] / uvw[2]).tolist() == pytest.approx([w / 2, h / 2], abs=1e-3)


def test_deformable_sampling_stays_fp32_under_autocast():
    from ddeval_plugins.sparse_perception.deformable import aggregate

    g = torch.Generator().manual_seed(0)
    maps = [torch.randn(1, 2, 8, 6, 10, generator=g), torch.randn(1, 2, 8, 3, 5, generator=g)]
    points = torch.rand(1, 2, 5, 3, 2, generator=g)
    weights = torch.rand(1, 5, 2, 2, 3, 4, generator=g)
    want = aggregate(maps, points, weights)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        got = aggregate([m.bfloat16() for m in maps], points, weights)
    assert got.dtype == torch.float32
    assert torch.allclose(got, aggregate([m.bfloat16().float() for m in maps], points, weights))
    assert torch.allclose(got, want, atol=0.1)


def test_projection_stays_fp32_under_fp16_autocast():
    """A point 80 m ahead of a 1266 px focal camera: its homogeneous pixel x (7.2e4) overflows fp16; under
    fp16 autocast the projection is still the fp32 one, exactly."""
    from ddeval_plugins.sparse_perception.deformable import project_points

    intrinsic = torch.tensor([[1266.0, 0.0, 816.0, 0.0], [0.0, 1266.0, 491.0, 0.0], [0.0, 0.0, 1.0, 0.0],
                              [0.0, 0.0, 0.0, 1.0]])
    to_cam = torch.tensor([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
    proj = (intrinsic @ to_cam)[None, None]  # (1, 1, 4, 4) lidar x forward -> camera z
    points = torch.tensor([[[[80.0, -5.0, 0.5], [10.0, 2.0, 0.0]]]])  # (1, 1, 2, 3)
    wh = torch.tensor([[[1600.0, 900.0]]])
    want = project_points(points, proj, wh)
    with torch.autocast("cpu", dtype=torch.float16):
        got = project_points(points, proj, wh)
        half = torch.einsum("bnij,bakj->bnaki", proj[..., :3, :], torch.cat([points, torch.ones(1, 1, 2, 1)], -1))
    assert half.dtype == torch.float16 and not torch.isfinite(half).all()  # what fp16 would have done
    assert got.dtype == torch.float32 and torch.equal(got, want) and torch.isfinite(got).all()
    assert want[0, 0, 0, 0].tolist() == pytest.approx([(816 + 1266 * 5 / 80) / 1600, (491 - 1266 * 0.5 / 80) / 900])


def test_device_check_differences_fail_on_nan_and_match_boxes_by_position():
    """gpu_check step 3: a NaN is an infinite difference (not 0); boxes are matched to the closest box of their
    class, so near-tied scores that swap two boxes' ranks do not count as a difference."""
    tool = _bench_tool("device_check")
    assert tool.max_diff(torch.tensor([1.0, 2.0]), torch.tensor([1.0, math.nan])) == math.inf
    assert tool.max_diff(None, torch.zeros(1)) == math.inf and tool.max_diff(None, None) == 0.0
    assert tool.max_diff(torch.tensor([1.0, 2.0]), torch.tensor([1.5, 2.0])) == 0.5
    boxes = torch.tensor([[0.0, 0, 0, 1, 1, 1, 0], [5.0, 0, 0, 2, 1, 1, 0], [9.0, 9, 0, 1, 1, 1, 0]])
    names = ["car", "car", "pedestrian"]
    swapped, swapped_names = boxes[[1, 0, 2]] + 0.01, [names[i] for i in (1, 0, 2)]
    assert tool.box_match_diff(boxes, names, swapped, swapped_names) == pytest.approx(0.01, abs=1e-6)
    assert tool.box_match_diff(boxes, names, boxes[:2], names[:2]) == math.inf  # no pedestrian on one side


CV = "configs/baselines/constant_velocity.py"


def test_cli_writes_json_and_markdown_and_refuses_to_overwrite(tmp_path, capsys):
    out = tmp_path / "cv.json"
    assert main(["--quiet", "benchmark", CV, "--iters", "3", "--warmup", "1", "--threads", "1",
                 "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["schema"] == "ddeval.benchmark" and doc["settings"]["iters"] == 3
    assert doc["result"]["timed_iterations"] == 3 and doc["frames"]["kind"] == "synthetic"
    assert doc["environment"]["torch_threads"] == 1 and "load_average_1_5_15" in doc["environment"]
    table = (tmp_path / "cv.md").read_text()
    assert "| frame | 1 |" in table and "FPS" in table
    before = out.read_text()
    assert main(["benchmark", CV, "--iters", "1", "--out", str(out)]) == 2
    assert "--overwrite" in capsys.readouterr().err and out.read_text() == before


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error of a machine without CUDA")
def test_cli_refuses_cuda_without_a_gpu(capsys):
    assert main(["benchmark", CV, "--device", "cuda"]) == 2
    err = capsys.readouterr().err
    assert "--device cuda" in err and "--device cpu" in err


def test_cli_refuses_unknown_modules(capsys):
    assert main(["benchmark", CV, "--iters", "1", "--modules", "nope"]) == 2
    assert "--modules nope" in capsys.readouterr().err


def _bench_tool(name):
    import importlib
    import sys
    from pathlib import Path

    folder = str(Path(__file__).resolve().parents[1] / "tools" / "benchmarks")
    if folder not in sys.path:
        sys.path.insert(0, folder)
    return importlib.import_module(name)


def test_planner_fit_recovers_known_costs_and_the_rows_are_the_issues():
    tool = _bench_tool("planners_time")
    rows = tool.planners([1, 2, 3, 5], [6, 18, 40, 80])
    names = [r.name for r in rows]
    assert names[:3] == ["sparsedrive", "vanilla_dp_20steps", "truncated_single_layer"]
    fit_rows = [(r.steps, r.samples) for r in rows if r.fit]
    assert fit_rows == [(1, 6), (2, 6), (3, 6), (5, 6), (2, 18), (2, 40), (2, 80)]  # (2, 6) once
    # times exactly 12 + s (3 + 0.25 n) ms: the fit returns those costs and no residual
    timed = [{"name": f"{s}x{n}", "steps": s, "samples": n, "time_ms": {"median": 12 + s * (3 + 0.25 * n)}}
             for s, n in fit_rows]
    fit = tool.fit_costs(timed)
    assert (fit["base_ms"], fit["per_step_ms"], fit["per_sample_step_ms"]) == pytest.approx((12, 3, 0.25))
    assert fit["rms_residual_ms"] < 1e-9 and tool.predict(fit, 20, 20) == pytest.approx(12 + 20 * 8)


def test_planners_record_the_denoising_loop_of_each_call():
    """A call that opens `sampling` (two `denoise` calls inside) and one that does not: per timed call the
    sampling span is recorded (slept 20 ms: measured 20-40 ms) with its decoder-call count, warm-up calls
    excluded; a call without the span gets no sampling entry."""
    tool = _bench_tool("planners_time")

    def diffusion() -> None:
        time.sleep(5 * MS)
        with section("sampling"):
            for _ in range(2):
                with section("denoise"):
                    time.sleep(10 * MS)

    recorded = {}
    with SpanRecorder(Clock(torch.device("cpu"))) as recorder:
        calls = tool.recording({"dd": diffusion, "sd": lambda: time.sleep(MS)}, recorder, recorded)
        times = tool.time_interleaved(calls, 1, 3, 2)
    assert {k: len(v) for k, v in recorded.items()} == {"dd": 4, "sd": 4} and len(times["dd"]) == 3
    entry = tool._sampling_entry(recorded["dd"][-3:])
    assert entry["decoder_calls"] == 2 and 20 <= entry["sampling_ms"]["median"] < 40
    assert tool._sampling_entry(recorded["sd"][-3:]) == {}
    assert tool.span_ms([("interaction", 3.0), ("sampling", 7.0), ("sampling/denoise", 2.0)], "sampling") == (7.0, 1)


def test_gpu_check_loss_falls_judges_the_terms_on_from_the_start(tmp_path):
    """gpu_check step 4: the score-gated terms (0 at iteration 1) may rise from 0 while the model learns; the check
    sums the terms on from the start (the total "loss" left out) and fails when they rise or any loss is not
    finite."""
    import argparse

    tool = _bench_tool("device_check")

    def verdict(on, gated) -> int:
        log = tmp_path / "log.jsonl"
        rows = [{"event": "train", "iter": i, "loss": a + b, "loss_cls": a, "loss_box": b}
                for i, (a, b) in enumerate(zip(on, gated))]
        log.write_text("\n".join(json.dumps(r) for r in rows) + "\n")
        return tool.loss_falls(argparse.Namespace(log=str(log)))

    rising = [0.0] + [0.5 * i for i in range(1, 12)]
    assert tool.loss_terms([{"loss": 3.0, "loss_cls": 2.0, "loss_box": 0.0}]) == (["loss_cls"], ["loss_box"])
    assert verdict([2.0 - 0.1 * i for i in range(12)], rising) == 0
    assert verdict([1.0 + 0.1 * i for i in range(12)], [0.0] * 12) == 1
    assert verdict([2.0 - 0.1 * i for i in range(11)] + [math.nan], rising) == 1
    assert verdict([2.0, 1.0], [0.0, 0.0]) == 1  # fewer than 10 iterations


def test_deformable_memory_fit_and_single_sample_agreement():
    tool = _bench_tool("deformable_scale")
    rows = [{"batch": b, "working_mib": 5 + 3 * b, "input_mib": 2 * b} for b in (1, 2, 4, 8)]
    fit = tool.memory_fit(rows)
    assert fit["mib_per_sample"] == pytest.approx(5) and fit["intercept_mib"] == pytest.approx(5)
    with torch.inference_mode():
        dfa = tool.block()
        x = tool.inputs(3, 7, (64, 32))
        out = dfa(**x)
        last = dfa(**{k: ([t[2:] for t in v] if isinstance(v, list) else v[2:]) for k, v in x.items()})
    assert out.shape == (3, 7, 512) and torch.allclose(out[2:], last, atol=1e-5)
