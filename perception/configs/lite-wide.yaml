# The environment's default world: lite's network on an 89.6 m square around each vehicle, so that the ego
# alone misses far objects its partners see (docs/environment.md#the-world). The same layers as lite (the
# network is convolutional; lite's weights load), twice the pillars for twice the area.
name: lite-wide
point_range: [-44.8, -44.8, -3.0, 44.8, 44.8, 1.0]
pillar_size: [0.4, 0.4]
max_points_per_pillar: 32
max_pillars_train: 24000
max_pillars_test: 32000
own_vehicle: [-1.95, -1.1, 2.95, 1.1]
pfn_channels: 32
backbone:
  layer_nums: [1, 2, 2]
  layer_strides: [2, 2, 2]
  num_filters: [32, 64, 96]
  upsample_strides: [1, 2, 4]
  num_upsample_filters: [48, 48, 48]
shrink_channels: 64
compression_ratio: 4
max_cav: 5
align_to_world: true
map_lattice: 0.8
anchors:
  - {name: vehicle, label: 0, size: [3.9, 1.6, 1.56], z: -1.0, positive: 0.6, negative: 0.45}
  - {name: pedestrian, label: 1, size: [0.6, 0.6, 1.7], z: -0.95, positive: 0.3, negative: 0.15}
