"""DiffusionDrive's planning head (tiny sizes), known answers: the reference checkpoint's keys; decoder calls, their
timestep labels and inputs for both schedules and 1-3 steps; the reference output is the last call's raw regression;
layer 2 pools at layer 1's prediction (gradients through the locations); gradients reach every learnable parameter;
positive assignment and loss values on hand-built cases; n_infer and "all" anchors; a short run's loss falls."""
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from ddeval.errors import InputError
from ddeval_plugins.diffusion_planning.decoder import diffusion_operation_order, validate_diffusion_order
from ddeval_plugins.diffusion_planning.head import build_diffusion_head
from ddeval_plugins.diffusion_planning.losses import diffusion_head_losses, diffusion_plan_loss, positive_anchor
from ddeval_plugins.diffusion_planning.schedule import inference_schedule
from ddeval_plugins.motion_planning.mode_queries import init_motion_anchors, init_plan_anchors
from ddeval_plugins.sparse_perception.anchor_blocks import BoxAnchorEncoder
from ddeval_plugins.sparse_perception.head import HeadOutput
from engine_utils import torch_threads
from test_diffusion_schedule import alpha_bar

MANIFEST = Path(__file__).parent / "data" / "reference_checkpoints" / "diffusiondrive_small_stage2.json"
D, A, C, K, T, B = 32, 7, 3, 3, 6, 2
OPS_PER_LAYER = len(diffusion_operation_order(1))


def _head(schedule="reference", steps=2, **kw):
    torch.manual_seed(0)
    kw = {"dropout": 0.0, "num_layers": 1, **kw}
    return build_diffusion_head(init_motion_anchors(C, 5, 4), init_plan_anchors(K, T), D, num_heads=4,
                                feature_map_scale=(4, 8), num_det=3, num_map=2, num_groups=4, num_levels=2,
                                num_cams=2, schedule=inference_schedule(schedule, steps, 8, 40), **kw)


def _projection():
    """Two forward-looking cameras 10 m behind the lidar (x right, y forward, z up -> camera x right, y down,
    z forward), f = 16, 64 x 32 pixels: the waypoints of short trajectories are in view."""
    cam = torch.tensor([[1.0, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 10], [0, 0, 0, 1]])
    k = torch.tensor([[16.0, 0, 32, 0], [0, 16, 16, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    return (k @ cam).expand(B, 2, 4, 4)


def _inputs(seed=1):
    g = torch.Generator().manual_seed(seed)
    def rand(*shape):
        return torch.randn(*shape, generator=g)

    det = HeadOutput(classification=[rand(B, A, C)], prediction=[rand(B, A, 11)], instance_feature=rand(B, A, D),
                     anchor_embed=rand(B, A, D), instance_id=torch.arange(A).repeat(B, 1))
    mp = HeadOutput(classification=[rand(B, 4, 3)], prediction=[rand(B, 4, 40)], instance_feature=rand(B, 4, D),
                    anchor_embed=rand(B, 4, D))
    fmaps = [rand(B, 2, D, 8, 16), rand(B, 2, D, 4, 8)]
    eye = torch.eye(4, dtype=torch.float64).repeat(B, 1, 1)
    metas = {"T_global": eye, "T_global_inv": eye, "projection_mat": _projection(),
             "image_wh": torch.tensor([64.0, 32.0]).expand(B, 2, 2)}
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        encoder = BoxAnchorEncoder((8, 8, 8, 8))
    return det, mp, fmaps, metas, encoder, None


def _run(head, command=(2, 0), **kw):
    return head(*_inputs(), torch.tensor(command), **kw)


def _batch():
    steps = torch.tensor([[0.1, 2.0]] * T)
    return {"agent_fut_offsets": [torch.ones(2, 4, 2), torch.ones(1, 4, 2)],
            "agent_fut_masks": [torch.ones(2, 4), torch.ones(1, 4)], "ego_status": torch.ones(B, 10),
            "ego_fut_trajs": steps.cumsum(0).expand(B, T, 2), "ego_fut_masks": torch.ones(B, T)}


@pytest.fixture(autouse=True)
def one_thread():
    """Tiny tensors: one thread is fastest (and fair to a shared CPU)."""
    with torch_threads(1):
        yield


INDICES = [(torch.tensor([0, 3]), torch.tensor([0, 1])), (torch.tensor([2]), torch.tensor([0]))]


class Recorder:
    """Forward hooks keeping the inputs / outputs of modules, per call."""

    def __init__(self, module, inputs=True):
        self.calls = []
        self.handle = module.register_forward_hook(
            lambda m, args, out: self.calls.append(args if inputs else out))


def test_reference_size_head_matches_the_checkpoint_manifest():
    ref = json.loads(MANIFEST.read_text())
    prefix = "head.motion_plan_head."
    want = {k[len(prefix):]: tuple(v) for part in ("params", "buffers") for k, v in ref[part].items()
            if k.startswith(prefix)}
    head = build_diffusion_head(np.zeros((10, 6, 12, 2)), np.zeros((3, 6, 6, 2)))
    have = {k: tuple(v.shape) for k, v in head.state_dict().items() if not k.endswith("_extra_state")}
    matched = sum(have.get(k) == s for k, s in want.items())
    assert (matched, len(want)) == (255, 255) and set(have) == set(want)
    assert sum(p.numel() for p in head.parameters()) == ref["by_top_module"]["head.motion_plan_head"] == 16367680
    assert {k for k, p in head.named_parameters() if not p.requires_grad} == {
        "motion_anchor", "plan_anchor", "instance_queue.ego_anchor"}


def test_operation_order_is_validated_and_map_attention_is_an_option():
    with pytest.raises(InputError, match=r"diff_operation_order\[1\]: expected one of traj_pooler"):
        validate_diffusion_order(["traj_pooler", "gnn", "diff_refine"])
    with pytest.raises(InputError, match="'traj_pooler' after every 'diff_refine'"):
        validate_diffusion_order(["traj_pooler", "diff_refine", "norm", "diff_refine"])
    order = diffusion_operation_order(2, map_cross_attention=True)
    assert order[3:9] == ["agent_cross_gnn", "norm", "map_cross_gnn", "norm", "anchor_cross_gnn", "norm"]
    assert len(order) == 2 * (OPS_PER_LAYER + 2) and _head(map_cross_attention=True).diff_layers.num_cascade == 2


@pytest.mark.parametrize("schedule", ["reference", "ddim"])
@pytest.mark.parametrize("steps", [1, 2, 3])
def test_decoder_calls_their_labels_and_inputs(schedule, steps):
    head = _head(schedule, steps).eval()
    labels, pooled = Recorder(head.time_mlp), Recorder(head.diff_layers[0].kps_generator)
    refine = Recorder(head.diff_layers[-1], inputs=False)  # layer 2's refinement
    noise = torch.randn(B, K, T, 2, generator=torch.Generator().manual_seed(3))
    out = _run(head, noise=noise)
    want = {"reference": {1: [0], 2: [20, 0], 3: [27, 13, 0]}, "ddim": {1: [8], 2: [8, 3], 3: [8, 5, 2]}}
    assert [c[0].tolist() for c in labels.calls] == [[t] * B for t in want[schedule][steps]]
    assert len(pooled.calls) == steps and list(out.labels) == want[schedule][steps]
    norm = head.normalizer
    x0 = norm.normalize(out.anchors.double()[:, torch.arange(K)])
    sample = alpha_bar(8) ** 0.5 * x0 + (1 - alpha_bar(8)) ** 0.5 * noise.double()  # the start: noise level t = 8
    targets = [t - 1 for t in want[schedule][steps]] if schedule == "reference" else want[schedule][steps][1:] + [-1]
    for i, (label, target) in enumerate(zip(want[schedule][steps], targets)):
        expect = norm.denormalize(sample.clamp(-1, 1)).flatten(-2)
        assert torch.allclose(pooled.calls[i][0].double(), expect, atol=1e-3), (i, label)
        pred = norm.normalize(refine.calls[i][1].double())  # layer 2's regression of call i, normalised
        eps = (sample - alpha_bar(label) ** 0.5 * pred) / (1 - alpha_bar(label)) ** 0.5
        ab_next = alpha_bar(target) if target >= 0 else 1.0
        sample = ab_next ** 0.5 * pred.clamp(-1, 1) + (1 - ab_next) ** 0.5 * eps
    last = refine.calls[-1][1]
    if schedule == "reference":  # the raw layer-2 regression of the last call (DiffusionDrive#85)
        assert torch.equal(out.trajectories, last)
    else:  # the final DDIM sample, here the clipped x0 of the last call
        assert torch.allclose(out.trajectories.double(), norm.denormalize(sample), atol=1e-4)
        assert torch.allclose(out.trajectories, norm.denormalize(norm.normalize(last)), atol=1e-5)
    assert torch.equal(out.logits, refine.calls[-1][0])


def test_layer2_pools_at_layer1_prediction_with_gradients():
    head = _head().train()
    first, second = Recorder(head.diff_layers[OPS_PER_LAYER - 1], inputs=False), \
        Recorder(head.diff_layers[OPS_PER_LAYER].kps_generator)
    out = _run(head, timesteps=torch.tensor([5, 30]))
    assert torch.equal(second.calls[0][0], first.calls[0][1].flatten(-2)) and second.calls[0][0].requires_grad
    # layer 1's regression reaches layer 2 only through the pooling locations
    out.plan_prediction[1].sum().backward()
    grad = head.diff_layers[OPS_PER_LAYER - 1].plan_reg_branch[0].weight.grad
    assert grad is not None and grad.abs().sum() > 0


@pytest.mark.parametrize("map_cross_attention", [False, True])
def test_gradients_reach_every_parameter_that_learns(map_cross_attention):
    head = _head(map_cross_attention=map_cross_attention).train()
    with torch.no_grad():
        for i, op in enumerate(head.diff_layers.operation_order):
            if op == "traj_pooler":  # zero at init (reference), which stops the camera encoder's gradient there
                head.diff_layers[i].weights_fc.weight.normal_(0, 0.1)
    losses, _ = diffusion_head_losses(_run(head), INDICES, _batch())
    assert {"loss_diff_cls_0", "loss_diff_reg_0", "loss_diff_cls_1", "loss_diff_reg_1", "loss_plan_status_0",
            "loss_motion_cls_0", "loss_motion_reg_0"} == set(losses)
    sum(losses.values()).backward()
    dead = [n for n, p in head.named_parameters() if p.requires_grad and (p.grad is None or p.grad.abs().sum() == 0)]
    assert dead == []
    assert ("map_cross_gnn" in head.diff_layers.operation_order) == map_cross_attention


def test_positive_anchor_and_loss_values_on_a_hand_built_case():
    anchors = torch.tensor([[[0.0, 1], [0, 1]], [[0, 2], [0, 2]], [[-1, 1], [-1, 1]]])[None]  # per step
    gt = torch.tensor([[[-0.9, 1.0], [3.0, 3.0]]])  # cumulative (-0.9, 1), (2.1, 4)
    assert positive_anchor(anchors, gt, torch.ones(1, 2)).item() == 1  # mean distances 1.90, 1.72, 2.33
    assert positive_anchor(anchors, gt, torch.tensor([[1.0, 0.0]])).item() == 2  # first step only: 0.9, 1.35, 0.1
    reg = torch.zeros(1, 3, 2, 2)
    reg[0, 0] = gt[0]  # a perfect prediction on another mode does not count
    out = diffusion_plan_loss(torch.zeros(1, 3), reg, torch.tensor([1]), gt, torch.ones(1, 2))
    assert torch.isclose(out["reg"], torch.tensor((0.9 + 1 + 3 + 3) / 4))
    # logits 0 (p = 0.5): 0.25 * 0.25 * ln 2 for the positive, 0.75 * 0.25 * ln 2 for each negative; mean; x0.5
    assert torch.isclose(out["cls"], torch.tensor(float((0.0625 + 2 * 0.1875) * np.log(2) / 3 * 0.5)))


def test_n_infer_repeats_anchors_with_fresh_noise_and_checks_given_noise():
    head = _head(n_infer=7).eval()
    out = _run(head, generator=torch.Generator().manual_seed(0))
    assert out.anchor_index.tolist() == [0, 1, 2, 0, 1, 2, 0] and out.trajectories.shape == (B, 7, T, 2)
    assert out.noise.shape == (B, 7, T, 2) and not torch.equal(out.noise[:, 0], out.noise[:, 3])
    assert not torch.allclose(out.trajectories[:, 0], out.trajectories[:, 3])
    head.reset()
    again = _run(head, generator=torch.Generator().manual_seed(0))
    assert torch.equal(out.trajectories, again.trajectories)
    head.reset()
    with pytest.raises(InputError, match=r"expected shape \(2, 7, 6, 2\)"):
        _run(head, noise=torch.zeros(B, K, T, 2))


def test_all_anchors_are_scored_together_whatever_the_command():
    head = _head(anchors="all").eval()
    noise = torch.randn(B, 3 * K, T, 2)
    out = _run(head, command=(0, 1), noise=noise)
    assert out.anchors.shape == (B, 3 * K, T, 2) and out.logits.shape == (B, 3 * K)
    head.reset()
    assert torch.equal(out.trajectories, _run(head, command=(2, 2), noise=noise).trajectories)
    gt_cmd = _head().eval()
    assert torch.equal(_run(gt_cmd, command=(1, 0)).anchors[0], out.anchors[0, K:2 * K])


def test_a_short_run_lowers_the_planning_loss():
    head = _head().train()
    opt = torch.optim.Adam([p for p in head.parameters() if p.requires_grad], lr=3e-3)
    torch.manual_seed(0)
    history = []
    for _ in range(30):
        head.reset()
        losses, _ = diffusion_head_losses(_run(head), INDICES, _batch())
        plan = sum(v for k, v in losses.items() if k.startswith("loss_diff_"))
        opt.zero_grad()
        (plan + sum(v for k, v in losses.items() if not k.startswith("loss_diff_"))).backward()
        opt.step()
        history.append(float(plan.detach()))
    assert np.mean(history[-5:]) < 0.5 * np.mean(history[:5])
