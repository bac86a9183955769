# The paper's study: Table 1 (structured scene-graph supervision) and Table 2 (current-state
# and temporal alignment ablation) of "relational grounding of latent world models", and a
# grounding table (raw against centred targets), on the
# built-in synthetic traffic world with the `small` LAW preset, 3 seeds.
#
#   sweep run grid.yaml --dry-run     # the 45 runs (15 settings x 3 seeds) it would start
#   sweep run grid.yaml               # run them (a rerun skips finished work)
#   sweep report --sweep paper-relational-grounding
#
# Rows that name the same setting are one run: Table 1's "LAW" is Table 2's (0, 0) row and
# Table 1's "Scene Graph" is Table 2's (0.10, 0.00) row.
name: paper-relational-grounding
description: LAW + scene-graph alignment, Tables 1 and 2 of the paper, synthetic data, small preset
# The published study this grid reproduces: the report puts its numbers beside ours.
paper: seed-2026-relational-grounding

data:
  source: synthetic
  synthetic_scenes: 100
  synthetic_seed: 0
model:
  preset: small
train:
  epochs: 6
# MiniLM reads 256 word pieces by default; on the synthetic world that cuts 50 % of the
# structured texts and 71 % of the captions (20 actors). The 12 nearest actors and MiniLM's
# full 512 positions keep both targets whole, so Table 1 compares the same content.
# Qwen3-Embedding's 32K context needs neither.
text:
  encoder: minilm
  max_length: 512
scene_graph:
  max_actors: 12

seeds: [0, 1, 2]

executor:
  jobs: null            # null: one run per GPU slot, or by CPU cores without a GPU
  runs_per_gpu: 1
  stale_after_s: 300    # a running run without a heartbeat this long goes back to pending
  max_attempts: 3

baseline: LAW

tables:
  table1:
    title: Influence of structured scene-graph supervision
    layout: horizons
    include:
      - {label: LAW, target: none}
      - {label: Unstructured Text, target: caption, lambda_sg: 0.1}
      - {label: Scene Graph, target: scene_graph, lambda_sg: 0.1}

  table2:
    title: Ablation of current-state and temporal semantic alignment
    layout: ablation
    set: {target: scene_graph}
    label: "sg={lambda_sg:.2f} temp={lambda_temp:.2f}"
    groups:
      - name: current-state
        grid:
          lambda_sg: [0.0, 0.05, 0.1, 0.25, 0.5, 1.0]
          lambda_temp: [0.0]
      - name: temporal
        include:
          - {lambda_sg: 0.0, lambda_temp: 0.1}
          - {lambda_sg: 0.0, lambda_temp: 0.5}
          - {lambda_sg: 0.05, lambda_temp: 0.05}
          - {lambda_sg: 0.1, lambda_temp: 0.1}
          - {lambda_sg: 0.25, lambda_temp: 0.25}
          - {lambda_sg: 0.5, lambda_temp: 0.5}

  # Is the latent grounded? The same settings with the targets as the encoder gives them and
  # centred (text.target_transform: center, fitted on the train split): the grounding report
  # (grounding.csv) puts retrieval beside L_SG and its floor. Scene Graph at lambda_SG 0.1
  # (Table 1) and Table 2's best published setting by L2 (0.5, 0.5); the untransformed rows
  # are Table 2's runs, so the table adds 2 settings x 3 seeds = 6 runs.
  grounding:
    title: Grounding of the latent, raw and centred text targets
    layout: horizons
    set: {target: scene_graph}
    include:
      - {label: "SG 0.10", lambda_sg: 0.1}
      - {label: "SG 0.10 centred", lambda_sg: 0.1, text.target_transform: center}
      - {label: "SG 0.50 temp 0.50", lambda_sg: 0.5, lambda_temp: 0.5}
      - {label: "SG 0.50 temp 0.50 centred", lambda_sg: 0.5, lambda_temp: 0.5, text.target_transform: center}

# Optuna search over the loss weights (`sweep search grid.yaml`), sharing the results
# database and warm-started from the grid's finished runs.
search:
  targets: [scene_graph]
  lambda_sg: {low: 0.0, high: 1.0}
  lambda_temp: {low: 0.0, high: 1.0}
  objective: both       # L2 and collision trade off: a Pareto front
  sampler: tpe
  pruner: none
  n_trials: 24
  n_parallel: 1
