description: >
  The purity term's weight in the tied last layer measured again with xpoint 0.4.7's head phase
  (issue 8), at the cpu-small study's budget (the cpu-small preset with its 20 epochs of the
  head alone, train.head_epochs; 16 epochs on all 800 training shapes, 3 seeds; selection on
  the 10 % holdout carved from the training split, every table number on val). Without the
  head phase (studies/cpu-small-levers.yaml, xpoint 0.4.4-0.4.5) the weights 0, 0.1, 0.5 and 1
  gave mAP 71.5, 70.6, 69.0, 68.5 against purity 0.51, 0.58, 0.60, 0.61; the head phase raised
  both ends' mAP (studies/cpu-small.yaml), so the middle of the trade is measured again here.
  proto and proto-no-purity are exactly the cells of studies/cpu-small.yaml (the same
  commands; copied in from runs/study-cpu-small rather than trained again);
  proto-purity-half and proto-purity-tenth weigh the term 0.5 and 0.1. Run with
  `OMP_NUM_THREADS=1 xpoint study studies/cpu-small-head-levers.yaml --out runs/study-cpu-small-head-levers --jobs 2`.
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
  proto-no-purity: {set: {train.last_layer_purity: 0.0}}
  proto-purity-half: {set: {train.last_layer_purity: 0.5}}
  proto-purity-tenth: {set: {train.last_layer_purity: 0.1}}
tables:
  ablations: [proto, proto-purity-half, proto-purity-tenth, proto-no-purity]
