# The AdaFusion paper's configuration on OPV2V (OpenCOOD's point_pillar hypes): 704 x 200 pillars of 0.4 m.
name: paper-opv2v
point_range: [-140.8, -40.0, -3.0, 140.8, 40.0, 1.0]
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
