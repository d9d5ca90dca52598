"""Sparse perception (SparseDrive / Sparse4D style) in pure PyTorch: backbone, neck, depth, DFA, heads' parts."""
from .anchor_blocks import BoxAnchorEncoder, BoxRefinement, PointAnchorEncoder, PointRefinement
from .blocks import AsymmetricFFN, MultiheadAttention, Scale, graph_attention, linear_relu_ln
from .decode import decode_detections, decode_map, to_nuscenes_boxes
from .decoder_layers import DECODER_OPS, DecoderLayers, sparse4d_operation_order, validate_operation_order
from .deformable import DeformableFeatureAggregation, aggregate, project_points
from .depth import DenseDepthNet
from .head import HeadOutput, Sparse4DHead, build_det_head, build_map_head
from .instance_bank import InstanceBank, project_box_anchors, project_point_anchors
from .keypoints import BoxKeyPointsGenerator, PointKeyPointsGenerator
from .layer_builders import det_layer_builders, map_layer_builders
from .model import PerceptionOutput, SparsePerception
from .losses import detection_loss, gaussian_focal_loss, map_loss, sigmoid_focal_loss
from .neck import FPN, GridMask
from .resnet import ResNet, load_torchvision_weights
from .targets import BoxTarget, PolylineTarget, focal_cost, normalize_polyline, polyline_permutations

__all__ = [
    "AsymmetricFFN",
    "BoxAnchorEncoder",
    "BoxKeyPointsGenerator",
    "BoxRefinement",
    "BoxTarget",
    "DECODER_OPS",
    "DecoderLayers",
    "DeformableFeatureAggregation",
    "DenseDepthNet",
    "FPN",
    "GridMask",
    "HeadOutput",
    "InstanceBank",
    "MultiheadAttention",
    "PerceptionOutput",
    "PointAnchorEncoder",
    "PointKeyPointsGenerator",
    "PointRefinement",
    "PolylineTarget",
    "ResNet",
    "Scale",
    "Sparse4DHead",
    "SparsePerception",
    "aggregate",
    "build_det_head",
    "build_map_head",
    "decode_detections",
    "decode_map",
    "det_layer_builders",
    "detection_loss",
    "focal_cost",
    "gaussian_focal_loss",
    "graph_attention",
    "linear_relu_ln",
    "load_torchvision_weights",
    "map_layer_builders",
    "map_loss",
    "normalize_polyline",
    "polyline_permutations",
    "project_box_anchors",
    "project_point_anchors",
    "project_points",
    "sigmoid_focal_loss",
    "sparse4d_operation_order",
    "to_nuscenes_boxes",
    "validate_operation_order",
]
