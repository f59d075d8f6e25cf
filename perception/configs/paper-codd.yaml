# The paper's configuration on CODD: OPV2V's grid with CODD's height range (z from -6 to 4 m) and both
# classes. Pedestrian anchors sit 0.8 m apart (stride 2 of 0.4 m pillars) against 0.6 m boxes, so an
# anchor halfway between two cells has IoU 0.06 with its pedestrian: KITTI's 0.5 / 0.35 would leave most
# pedestrians with only their forced best anchor; 0.3 / 0.15 gives about half of them a second one.
name: paper-codd
point_range: [-140.8, -40.0, -6.0, 140.8, 40.0, 4.0]
pillar_size: [0.4, 0.4]
max_points_per_pillar: 32
max_pillars_train: 32000
max_pillars_test: 70000
own_vehicle: [-1.95, -1.1, 2.95, 1.1]
pfn_channels: 64
backbone:
  layer_nums: [3, 5, 8]
  layer_strides: [2, 2, 2]
  num_filters: [64, 128, 256]
  upsample_strides: [1, 2, 4]
  num_upsample_filters: [128, 128, 128]
shrink_channels: 256
compression_ratio: 0
max_cav: 7
anchors:
  - {name: vehicle, label: 0, size: [3.9, 1.6, 1.56], z: -1.0, positive: 0.6, negative: 0.45}
  - {name: pedestrian, label: 1, size: [0.6, 0.6, 1.7], z: -0.95, positive: 0.3, negative: 0.15}
