description: >
  The prototypical model against its baseline twin on the synthetic benchmark, 3 seeds, sized for
  this project's 2-core machine while it is shared (load ~16): the cpu-small preset on the first
  400 training shapes (360 train + 40 selection holdout) for 8 epochs, val = all 200 val shapes
  over their 2048 annotated points. Run with
  `OMP_NUM_THREADS=1 xpoint study studies/cpu-small.yaml --out runs/study-cpu-small --jobs 2`.
  best.pt of every run is picked on the selection holdout (10 % of the training shapes); every
  number in the tables is on val. The single-seed ablations run after the headline cells.
data: data/synth
make_data: {train: 800, val: 200, seed: 0}
preset: cpu-small
set:
  train.push_refit: cap       # what these cells ran with (the default then); the default is now
                              # class, chosen on their selection holdouts (docs/push-refit-cpu-small.md)
  data.max_train_shapes: 400
  train.epochs: 8
  train.val_every: 0          # val is evaluated once, on best.pt (over the annotated points)
seeds: [0, 1, 2]
threads: 1
audit: {shapes: 100, stability: false}
variants:
  proto: {}
  baseline: {set: {model.prototypes: false}}
  proto-benchmark-dice: {set: {loss.dice_form: benchmark}, seeds: [0]}
  proto-diversity: {set: {loss.diversity: 0.5}, seeds: [0]}
  proto-reseed: {set: {train.push_epochs: [6], train.reseed_dead: true}, seeds: [0]}
  proto-pa1: {set: {model.prototypes_per_class: 1}, seeds: [0]}
tables:
  headline: [baseline, proto]
  pa: [proto-pa1, proto]
  ablations: [proto, proto-benchmark-dice, proto-diversity, proto-reseed]
