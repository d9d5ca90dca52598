"""ddeval.data.dataset on the tiny synthetic dataset: projection onto painted pixels, flips, depth, batches."""
from __future__ import annotations

import functools

import numpy as np
import pytest
import torch

from ddeval.data.collate import collate
from ddeval.data.dataset import DatasetConfig, NuScenesE2EDataset
from ddeval.vocab import CAMERAS, DETECTION_CLASSES
from ddeval.data.transforms import (IMAGENET_MEAN, IMAGENET_STD, ImageAug, load_image_bgr, project_points,
                                    resize_crop_flip_rotate)
from ddeval.data import targets as T

NO_PHOTO = DatasetConfig(photometric=False)


@pytest.fixture(scope="module")
def infos_dir(tiny_root, tmp_path_factory):
    """train.pkl / val.pkl of the tiny dataset, written by the package's converter."""
    from ddeval.data.convert import create_data

    out = str(tmp_path_factory.mktemp("infos"))
    create_data(tiny_root, "v1.0-mini", out, workers=1, overwrite=True, progress=False)
    return out


@pytest.fixture(scope="module")
def val(infos_dir):
    return NuScenesE2EDataset(f"{infos_dir}/val.pkl")


def _denormalise(img: torch.Tensor) -> np.ndarray:
    """(3, H, W) normalised RGB -> (H, W, 3) RGB 0..255."""
    return img.numpy().transpose(1, 2, 0) * np.array(IMAGENET_STD) + np.array(IMAGENET_MEAN)


@functools.lru_cache(maxsize=2)
def _world(scene_name: str):
    """Rebuild the simulated world of one tiny scene (generation is deterministic, seed 0): city, scene, ground."""
    from ddeval.synthetic.camera import prepare_ground
    from ddeval.synthetic.generate import scene_world

    city, world = scene_world("tiny", scene_name, seed=0)
    return city, world, prepare_ground(city.layers)


def _check_centres_on_painted_pixels(ds, nusc, index, key_extra=None):
    """Project every GT centre with projection_mat into the network input; the renderer's instance map, put
    through the same image transform as the camera image, shows that very object there. Also returns, per centre,
    the colour difference between the network input there and the source image at the inverse-mapped pixel."""
    from ddeval.synthetic.camera import render_camera
    from ddeval.synthetic.tokens import token
    from ddeval.geometry import transform_matrix

    item = ds[dict(index=index, **(key_extra or {}))]
    info = ds.infos[index]
    sample = nusc.get("sample", info["token"])
    scene = nusc.get("scene", sample["scene_token"])
    city, world, ground = _world(scene["name"])
    t0 = nusc.get("sample", scene["first_sample_token"])["timestamp"]
    aug = ImageAug.from_dict(item["aug"])
    a_inv = np.linalg.inv(aug.matrix())
    w, h = item["image_wh"][0].tolist()
    inst_tokens = [nusc.instance[int(i)]["token"] for i in item["instance_ids"]]
    hits = total = 0
    colour_err = []
    for c, channel in enumerate(CAMERAS):
        sd = nusc.get("sample_data", sample["data"][channel])
        cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        pose = nusc.get("ego_pose", sd["ego_pose_token"])
        cam2global = transform_matrix(pose["translation"], pose["rotation"]) @ transform_matrix(
            cs["translation"], cs["rotation"])
        objects = world.objects_at((sd["timestamp"] - t0) / 1e6, 80.0)
        _, instance = render_camera(ground, objects, np.array(cs["camera_intrinsic"]), cam2global,
                                    sd["width"], sd["height"])
        ids = instance + 1  # 0 = nothing painted; encoded in two channels to survive the image transform
        code = np.stack([ids % 256, ids // 256, np.zeros_like(ids)], axis=-1).astype(np.uint8)
        code = np.round(resize_crop_flip_rotate(code, aug)).astype(np.int64)
        painted_aug = code[..., 0] + 256 * code[..., 1] - 1
        src = load_image_bgr(info["cams"][channel]["data_path"])[..., ::-1].astype(np.float64)
        net = _denormalise(item["img"][c])
        uv, depth = project_points(item["projection_mat"][c].double().numpy(), item["gt_bboxes_3d"][:, :3].numpy())
        for j in range(len(uv)):
            u, v = uv[j]
            if not (depth[j] > 1.0 and 2 <= u < w - 2 and 2 <= v < h - 2):
                continue
            ann = nusc.get("sample_annotation", _ann(nusc, sample, inst_tokens[j]))
            if ann["visibility_token"] != "4":
                continue
            total += 1
            painted = painted_aug[int(v), int(u)]
            hits += 0 <= painted < len(objects) and \
                token("instance", scene["name"], int(objects.ids[painted])) == inst_tokens[j]
            us, vs, _ = a_inv[:3, :3] @ np.array([u, v, 1.0])
            if 0 <= us < sd["width"] and 0 <= vs < sd["height"]:
                colour_err.append(np.abs(net[int(v), int(u)] - src[int(vs), int(us)]).mean())
    return hits, total, np.array(colour_err)


def _ann(nusc, sample, instance_token):
    return next(t for t in sample["anns"] if nusc.get("sample_annotation", t)["instance_token"] == instance_token)


@pytest.mark.parametrize("aug", [None, dict(resize=0.9, resize_wh=(720, 405), crop=(9, 140, 713, 396), flip=True,
                                            rotate_deg=4.0)], ids=["test", "flip_rotate"])
def test_box_centres_project_onto_their_painted_pixels(val, tiny_nusc, aug):
    ds = val if aug is None else val.with_config(photometric=False)
    hits = total = 0
    errs = []
    for index in ((0,) if aug is None else (4,)):
        h, t, e = _check_centres_on_painted_pixels(ds, tiny_nusc, index, None if aug is None else {"aug": aug})
        hits, total, errs = hits + h, total + t, errs + list(e)
    assert total >= 5
    assert hits / total >= 0.9
    errs = np.array(errs)
    assert np.median(errs) < 20 and np.mean(errs < 40) >= 0.8


def test_test_item_fields_and_exact_preprocessing(val):
    item = val[0]
    info = val.infos[0]
    assert item["img"].shape == (6, 3, 256, 704) and item["img"].dtype == torch.float32
    assert item["projection_mat"].shape == (6, 4, 4) and item["projection_mat"].dtype == torch.float32
    assert item["image_wh"].tolist() == [[704.0, 256.0]] * 6
    assert isinstance(item["timestamp"], float) and item["timestamp"] == info["timestamp"] / 1e6
    assert item["new_sequence"] and not val[1]["new_sequence"]
    # T_global from the pose fields, independently with pyquaternion
    from pyquaternion import Quaternion

    l2e, e2g = np.eye(4), np.eye(4)
    l2e[:3, :3], l2e[:3, 3] = Quaternion(info["lidar2ego_rotation"]).rotation_matrix, info["lidar2ego_translation"]
    e2g[:3, :3], e2g[:3, 3] = Quaternion(info["ego2global_rotation"]).rotation_matrix, info["ego2global_translation"]
    np.testing.assert_allclose(item["T_global"].numpy(), e2g @ l2e, atol=1e-9)
    assert item["T_global"].dtype == torch.float64
    np.testing.assert_allclose((item["T_global"] @ item["T_global_inv"]).numpy(), np.eye(4), atol=1e-9)
    # the image: Pillow bicubic resize by the test factor, bottom crop, RGB, ImageNet statistics
    from PIL import Image

    bgr = load_image_bgr(info["cams"]["CAM_FRONT"]["data_path"])
    resize = max(256 / bgr.shape[0], 704 / bgr.shape[1])
    size = (int(bgr.shape[1] * resize), int(bgr.shape[0] * resize))
    top = size[1] - 256
    ref = np.asarray(Image.fromarray(bgr).resize(size, Image.BICUBIC), dtype=np.float64)[top:, :704, ::-1]
    np.testing.assert_allclose(_denormalise(item["img"][0]), ref, atol=1e-3)
    # targets: filters and absolute futures
    keep = ((info["num_lidar_pts"] > 0) & np.isin(info["gt_names"], DETECTION_CLASSES)
            & (np.hypot(info["gt_boxes"][:, 0], info["gt_boxes"][:, 1]) <= 55))
    assert len(item["gt_bboxes_3d"]) == keep.sum() and item["gt_bboxes_3d"].shape[1] == 9
    np.testing.assert_allclose(item["ego_fut_trajs"].numpy(), np.cumsum(info["gt_ego_fut_trajs"], 0), atol=1e-5)
    assert item["command"].item() == int(np.argmax(info["gt_ego_fut_cmd"]))
    assert item["gt_map_pts"].shape[1:] == (38, 20, 2) and len(item["gt_map_labels"]) == len(item["gt_map_pts"])
    assert len(item["fut_boxes"]) == int(info["gt_ego_fut_masks"].sum())
    assert "gt_depth" not in item
    np.testing.assert_allclose(item["focal"].numpy(), [c["cam_intrinsic"][0, 0] * resize
                                                      for c in info["cams"].values()], rtol=1e-6)


def test_horizontal_flip_mirrors_image_and_projection(val):
    base = dict(resize=0.88, resize_wh=(704, 396), crop=(0, 140, 704, 396))
    a = val[dict(index=2, aug=base)]
    b = val[dict(index=2, aug=dict(base, flip=True))]
    torch.testing.assert_close(b["img"], a["img"].flip(-1), rtol=0, atol=0)
    pts = a["gt_bboxes_3d"][:, :3].numpy()
    for c in range(6):
        uv_a, d_a = project_points(a["projection_mat"][c].double().numpy(), pts)
        uv_b, d_b = project_points(b["projection_mat"][c].double().numpy(), pts)
        ok = d_a > 0.1
        np.testing.assert_allclose(uv_b[ok, 0], 704 - uv_a[ok, 0], atol=1e-3)
        np.testing.assert_allclose(uv_b[ok, 1], uv_a[ok, 1], atol=1e-3)


def test_train_items_are_seeded_and_depth_lies_on_projected_points(infos_dir):
    ds = NuScenesE2EDataset(f"{infos_dir}/train.pkl", DatasetConfig(input_wh=(352, 128)), train=True)
    key = dict(index=3, aug_seed=11)
    a, b, other = ds[key], ds[key], ds[dict(index=3, aug_seed=12)]
    torch.testing.assert_close(a["img"], b["img"], rtol=0, atol=0)
    assert a["aug"] == b["aug"] and a["aug"] != other["aug"]
    assert a["img"].shape == (6, 3, 128, 352)
    assert 0.2 * 2 - 1e-9 <= a["aug"]["resize"] <= 0.235 * 2 + 1e-9  # 800 x 450 source: twice 1600 x 900's
    assert [d.shape for d in a["gt_depth"]] == [(6, 32, 88), (6, 16, 44), (6, 8, 22)]
    # independent check of the stride-4 map: every cell holds the nearest point that rounds into it
    pts = T.load_points(ds.infos[3]["lidar_path"])[:, :3]
    for c in range(6):
        uv, d = project_points(a["projection_mat"][c].double().numpy(), pts)
        u, v = np.round(uv[:, 0]), np.round(uv[:, 1])
        ok = (d >= 0.1) & (u >= 0) & (u < 352) & (v >= 0) & (v < 128)
        expected = np.full((32, 88), -1.0)
        for uu, vv, dd in zip(u[ok], v[ok], np.clip(d[ok], 0.1, 60.0)):
            cell = (int(vv) // 4, int(uu) // 4)
            expected[cell] = dd if expected[cell] < 0 else min(expected[cell], dd)
        np.testing.assert_allclose(a["gt_depth"][0][c].numpy(), expected, atol=1e-4)
        assert (expected > 0).sum() > 20


def test_sampler_and_collate_through_a_dataloader(infos_dir):
    ds = NuScenesE2EDataset(f"{infos_dir}/train.pkl", DatasetConfig(input_wh=(352, 128)), train=True)
    sampler = ds.train_sampler(batch_size=2, seed=0)
    loader = torch.utils.data.DataLoader(ds, batch_sampler=sampler, collate_fn=collate, num_workers=0)
    batches = [b for _, b in zip(range(3), loader)]
    b = batches[0]
    assert b["img"].shape == (2, 6, 3, 128, 352) and b["projection_mat"].shape == (2, 6, 4, 4)
    assert b["image_wh"].shape == (2, 6, 2) and b["timestamp"].dtype == torch.float64
    assert b["T_global"].shape == (2, 4, 4) and b["ego_status"].shape == (2, 10)
    assert b["ego_fut_trajs"].shape == (2, 6, 2) and b["command"].shape == (2,)
    assert [d.shape for d in b["gt_depth"]] == [(2, 6, 32, 88), (2, 6, 16, 44), (2, 6, 8, 22)]
    assert isinstance(b["gt_bboxes_3d"], list) and len(b["gt_bboxes_3d"]) == 2
    assert b["gt_map_pts"][0].shape[1:] == (38, 20, 2)
    assert b["new_sequence"].tolist() == [True, True]
    assert batches[1]["new_sequence"].tolist() == [False, False]
    assert (batches[1]["index"] - b["index"]).tolist() == [1, 1]  # each slot streams on through its sequence
    assert b["aug"][0] == batches[1]["aug"][0]  # augmentation constant along a sequence
    assert (batches[1]["timestamp"] - b["timestamp"]).abs().max() < 1.0


def test_rotation_3d_keeps_projection_and_global_frame_consistent(val):
    base = dict(resize=0.44, resize_wh=(352, 198), crop=(0, 70, 352, 198))
    ds = val.with_config(input_wh=(352, 128))
    a = ds[dict(index=1, aug=base)]
    b = ds[dict(index=1, aug=dict(base, rotate_3d=0.3))]
    pa, pb = a["gt_bboxes_3d"][:, :3].double().numpy(), b["gt_bboxes_3d"][:, :3].double().numpy()
    assert not np.allclose(pa, pb)
    for c in range(6):  # the rotated boxes project where the original ones did (float32 matrices and boxes:
        # points near a camera's plane project far outside the image, hence the relative tolerance)
        np.testing.assert_allclose(project_points(b["projection_mat"][c].double().numpy(), pb)[0],
                                   project_points(a["projection_mat"][c].double().numpy(), pa)[0],
                                   rtol=1e-4, atol=1e-2)
    ga = pa @ a["T_global"][:3, :3].numpy().T + a["T_global"][:3, 3].numpy()
    gb = pb @ b["T_global"][:3, :3].numpy().T + b["T_global"][:3, 3].numpy()
    np.testing.assert_allclose(ga, gb, atol=1e-4)
    np.testing.assert_allclose(np.linalg.norm(b["ego_fut_trajs"].numpy(), axis=1),
                               np.linalg.norm(a["ego_fut_trajs"].numpy(), axis=1), atol=1e-4)
    torch.testing.assert_close(a["img"], b["img"])  # images do not change


def test_stored_paths_are_remapped_under_data_root(val, tiny_root):
    import copy

    infos = copy.deepcopy(val.infos[:2])
    for info in infos:
        info["lidar_path"] = "./data/nuscenes/" + info["lidar_path"][len(tiny_root) + 1:]
        for cam in info["cams"].values():
            cam["data_path"] = "./data/nuscenes/" + cam["data_path"][len(tiny_root) + 1:]
    ds = NuScenesE2EDataset(infos, DatasetConfig(input_wh=(352, 128), data_root=tiny_root), train=True)
    assert ds.resolve(infos[0]["lidar_path"]) == val.infos[0]["lidar_path"]
    assert ds[0]["img"].shape == (6, 3, 128, 352)
    bare = NuScenesE2EDataset(infos, DatasetConfig(with_images=False))
    item = bare[1]
    assert "img" not in item and item["gt_bboxes_3d"].shape[1] == 9 and item["T_global"].shape == (4, 4)
