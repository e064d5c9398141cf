"""A deterministic synthetic KITTI generator: stereo pairs, exact disparity, LiDAR and labels.

Scenes (a ground plane, buildings, KITTI-like boxes for Car, Van, Pedestrian and Cyclist) are
built in rect coordinates and ray-cast through KITTI's real camera model (P2 left, P3 right) and
through an HDL-64E-like LiDAR placed by Tr_velo_to_cam; the files follow the KITTI 3D object
layout plus KITTI-style disp_occ_0 disparity. Modules, in the order the data flows:

- calibrations: real KITTI calibrations, one per KITTI image size.
- scene: scene sampling and the box representation shared by everything below.
- raycast: first hits of rays against the ground and oriented boxes.
- texture: band-limited procedural value noise.
- appearance: texture, shading and reflectance at ray hits.
- render: camera rays, colour images, surface ids and exact dense disparity.
- lidar: the 64-beam scan, in velodyne coordinates.
- annotate: label_2 objects (truncation, occlusion, DontCare) from geometry.
- writer: encoding and atomic writing of the KITTI layout and ImageSets.
- generate: one frame from (seed, index), and the whole dataset.
"""

from pipeline.synthetic.generate import (
    SyntheticFrame,
    SyntheticSummary,
    generate_synthetic_kitti,
    render_frame,
)

__all__ = ["SyntheticFrame", "SyntheticSummary", "generate_synthetic_kitti", "render_frame"]
