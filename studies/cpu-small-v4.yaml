description: >
  xpoint 0.3.0's study (results: docs/study-cpu-small-v4.md), kept for its ablations; the
  `train.push_select: pure` below is that version's default push, so that it reruns as it ran.
  The prototypical model (the recipe of xpoint's defaults: a linear add-on layer, anchors started
  on training points, mu fixed at 1, ProtoPNet's per-point cluster loss, head initialised at
  +8/-4, the pure push, a head-only last layer after the final push) against its baseline twin on the
  synthetic benchmark, 3 seeds, sized for this project's 2-core machine: the cpu-small preset on
  the first 400 training shapes (360 train + 40 selection holdout) for 8 epochs, val = all 200
  val shapes over their 2048 annotated points. Run with
  `OMP_NUM_THREADS=1 xpoint study studies/cpu-small-v4.yaml --out runs/study-cpu-small-v4 --jobs 2`.
  best.pt of every run is picked on the selection holdout (10 % of the training shapes); every
  number in the tables is on val. The single-seed ablations each turn one part of the recipe
  back to what it was before (the paper's cluster loss, the +1/-0.5 head, a learnt mu with the
  class refit, random anchors, no add-on layer, the nearest-point push and the distinct push, each over 3 seeds) or add
  one (a BatchNorm in the add-on layer, a standardised start of the add-on, the per-point
  separation loss, sigma learnt in the last layer, sigma started at 0.25) or change P_a / the
  Dice form; they run after the headline cells.
data: data/synth
make_data: {train: 800, val: 200, seed: 0}
preset: cpu-small
set:
  data.max_train_shapes: 400
  train.epochs: 8
  train.val_every: 0          # val is evaluated once, on best.pt (over the annotated points)
  train.push_select: pure     # xpoint 0.3.0's default push
seeds: [0, 1, 2]
threads: 1
audit: {shapes: 100, stability: false}
variants:
  proto: {}
  baseline: {set: {model.prototypes: false}}
  proto-nearest-push: {set: {train.push_select: nearest}}
  proto-distinct-push: {set: {train.push_select: distinct}}
  proto-paper-cluster: {set: {loss.cluster_form: paper}, seeds: [0]}
  proto-head1: {set: {model.head_init: 1.0}, seeds: [0]}
  proto-learnt-mu: {set: {model.learn_mu: true, train.push_refit: class}, seeds: [0]}
  proto-random-anchors: {set: {train.init_anchors: random}, seeds: [0]}
  proto-no-add-on: {set: {model.add_on: false}, seeds: [0]}
  proto-last-layer-sigma: {set: {train.last_layer_sigma: true}, seeds: [0]}
  proto-centred-add-on: {set: {model.add_on_centre: true}, seeds: [0]}
  proto-pa1: {set: {model.prototypes_per_class: 1}, seeds: [0]}
  proto-pa5: {set: {model.prototypes_per_class: 5}, seeds: [0]}
  proto-benchmark-dice: {set: {loss.dice_form: benchmark}, seeds: [0]}
  proto-per-point-separation: {set: {loss.separation_form: per_point}, seeds: [0]}
  proto-sigma-init-0.25: {set: {model.sigma_init: 0.25}, seeds: [0]}
  proto-standardised-add-on: {set: {train.init_add_on: standardise}, seeds: [0]}
tables:
  headline: [baseline, proto]
  pa: [proto-pa1, proto, proto-pa5]
  ablations: [proto, proto-distinct-push, proto-nearest-push, proto-paper-cluster, proto-head1, proto-learnt-mu, proto-random-anchors, proto-no-add-on, proto-centred-add-on, proto-standardised-add-on, proto-per-point-separation, proto-sigma-init-0.25, proto-last-layer-sigma, proto-benchmark-dice]
