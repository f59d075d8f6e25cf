# Sized for CPUs, so that RL runs on a laptop: a 64 m square around each vehicle in 0.4 m pillars (small
# enough for pedestrians), a thinner and shallower pyramid. See benchmarks/perception.py for its speed.
name: lite
point_range: [-32.0, -32.0, -3.0, 32.0, 32.0, 1.0]
pillar_size: [0.4, 0.4]
max_points_per_pillar: 32
max_pillars_train: 12000
max_pillars_test: 16000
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
align_to_world: true  # every map in world axes: partners' maps fuse by translation (docs/detector.md)
map_lattice: 0.8  # ... centred on a world lattice of output cells: exact poses move maps by whole cells
anchors:
  - {name: vehicle, label: 0, size: [3.9, 1.6, 1.56], z: -1.0, positive: 0.6, negative: 0.45}
  - {name: pedestrian, label: 1, size: [0.6, 0.6, 1.7], z: -0.95, positive: 0.3, negative: 0.15}
