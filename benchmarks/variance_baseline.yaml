# The seed-to-seed spread of the default study's LAW baseline (docs/study_design.md):
# grid.yaml's world, preset, training and text settings, the baseline alone, 6 seeds.
#
#   sweep run benchmarks/variance_baseline.yaml --jobs 2
#   python benchmarks/variance_split.py --db results/results.db --sweep variance-baseline
name: variance-baseline
description: LAW baseline of grid.yaml at 6 seeds, for the variance split and the power calculation

data:
  source: synthetic
  synthetic_scenes: 100
  synthetic_seed: 0
model:
  preset: small
train:
  epochs: 6
text:
  encoder: minilm
  max_length: 512
scene_graph:
  max_actors: 12

seeds: {count: 6}

executor:
  jobs: 2
  runs_per_gpu: 1
  stale_after_s: 300
  max_attempts: 2

baseline: LAW

tables:
  baseline:
    title: LAW baseline, seed to seed
    include:
      - {label: LAW, target: none}
