description: >
  The prototypical model (xpoint's cpu-small recipe: a linear add-on layer, anchors started on
  training points, mu fixed at 1, the head initialised at +8/-4, CE + Dice (the paper's cluster
  and separation terms at weight 0 in this preset), the alive push at the end and a last layer
  in which the add-on trains with every anchor tied to its source point, with a soft support
  purity term at weight 1, then since xpoint 0.4.7 20 epochs of the head alone on the final
  activations, train.head_epochs) against its baseline
  twin on the synthetic benchmark, 3 seeds, at the budget of the shipped example model: the
  cpu-small preset (16 epochs) on all 800 training shapes (713 train + 87 selection holdout),
  val = all 200 val shapes over their 2048 annotated points. Run with
  `OMP_NUM_THREADS=1 xpoint study studies/cpu-small.yaml --out runs/study-cpu-small --jobs 2`.
  best.pt of every run is picked on the selection holdout (10 % of the training shapes); every
  number in the tables is on val. Cell proto/seed0 is the shipped example model
  (examples/make_example_models.py). The ablations turn one part of the recipe back: no purity
  term; then, from that, the paper's cluster and separation terms at weight 1, and the pure
  push (xpoint 0.3.0's); and the head-only last layer (no tied add-on, so no purity term).
  proto-consistency adds the soft consistency term (xpoint 0.4.1) to the recipe; it was
  measured on the unseen training shapes first and not adopted there. proto-pa1 and
  proto-pa5 (xpoint 0.4.3) are the recipe with 1 and 5 prototypes per class instead of 3,
  the paper's P_a ablation. The levers measured after it (xpoint 0.4.4) are in
  studies/cpu-small-levers.yaml, so that this grid still finishes in about an hour.
  Every cell was run again with xpoint 0.4.7 on a fresh machine (the head phase in the
  preset; 0.4.6's tables are docs/study-cpu-small.md as of commit 04d7484, its recipe cells
  also the `proto` rows of docs/study-cpu-small-levers.md); the baseline cells, which have
  no push and so no head phase, reproduced 0.4.6's val metrics bit for bit. The recipe was
  chosen on training shapes the runs never saw (docs/recipe-search.md), not on these numbers; xpoint 0.3.0's study, with its own
  ablations at 8 epochs on 400 shapes, is docs/study-cpu-small-v4.md.
data: data/synth
make_data: {train: 800, val: 200, seed: 0}
preset: cpu-small
set:
  train.val_every: 0          # val is evaluated once, on best.pt (over the annotated points)
seeds: [0, 1, 2]
threads: 1
audit: {shapes: 100, stability: false}
variants:
  proto: {}
  baseline: {set: {model.prototypes: false}}
  proto-no-purity: {set: {train.last_layer_purity: 0.0}}
  proto-paper-losses: {set: {loss.cluster: 1.0, loss.separation: 1.0, train.last_layer_purity: 0.0}}
  proto-no-tie: {set: {train.last_layer_add_on: false}}
  proto-pure-push: {set: {train.push_select: pure, train.last_layer_purity: 0.0}, seeds: [0]}
  proto-consistency: {set: {train.last_layer_consistency: 1.0}}
  proto-pa1: {set: {model.prototypes_per_class: 1}}
  proto-pa5: {set: {model.prototypes_per_class: 5}}
tables:
  headline: [baseline, proto]
  pa: [proto-pa1, proto, proto-pa5]
  ablations: [proto, proto-no-purity, proto-paper-losses, proto-no-tie, proto-pure-push, proto-consistency]
