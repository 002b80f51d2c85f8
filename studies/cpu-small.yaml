description: >
  The cpu-small recipe on the synthetic benchmark (800 train / 200 val shapes), 3 seeds of the
  prototypical model and its baseline twin, plus single-seed ablations of the recipe. Sized for
  this project's 2-core machine: `xpoint study studies/cpu-small.yaml --out runs/study-cpu-small
  --jobs 2` (OMP_NUM_THREADS=1). best.pt of every run is picked on the selection holdout (10 % of
  the training split); every number in the tables is on val.
data: data/synth
make_data: {train: 800, val: 200, seed: 0}
preset: cpu-small
set:
  train.val_every: 0          # val is evaluated once, on best.pt (over the annotated points)
seeds: [0, 1, 2]
threads: 1
audit: {shapes: 100}
variants:
  proto: {}
  baseline: {set: {model.prototypes: false}}
  proto-benchmark-dice: {set: {loss.dice_form: benchmark}, seeds: [0]}
  proto-diversity: {set: {loss.diversity: 0.5}, seeds: [0]}
  proto-reseed: {set: {train.push_epochs: [12], train.reseed_dead: true}, seeds: [0]}
  proto-pa1: {set: {model.prototypes_per_class: 1}, seeds: [0]}
tables:
  headline: [baseline, proto]
  pa: [proto-pa1, proto]
  ablations: [proto, proto-benchmark-dice, proto-diversity, proto-reseed]
