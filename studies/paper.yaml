description: >
  The paper's grid for a GPU: 3 seeds of the prototypical model and its baseline twin with the
  paper's settings (AdamW 1e-3, 25 epochs, batch 96, D 128, 2048 points), the P_a ablation
  (1, 3, 5), the backbones (PointNet++ MSG, DGCNN) and the multi-label task, on the
  3D-AffordanceNet full-shape split converted with `xpoint data convert` into data/affordancenet
  (train.h5, val.h5). `xpoint study studies/paper.yaml --out runs/study-paper`. Not run in this
  project (no GPU session was lent and the real files cannot be downloaded here).
data: data/affordancenet
preset: paper
device: auto
set:
  train.val_every: 5
  train.push_epochs: [10, 20]
seeds: [0, 1, 2]
audit: {shapes: 200}
variants:
  proto: {}
  baseline: {set: {model.prototypes: false}}
  proto-pa1: {set: {model.prototypes_per_class: 1}}
  proto-pa5: {set: {model.prototypes_per_class: 5}}
  proto-dgcnn: {set: {model.backbone: dgcnn, model.knn: 40}}
  baseline-dgcnn: {set: {model.backbone: dgcnn, model.knn: 40, model.prototypes: false}}
  proto-multilabel: {set: {model.task: multilabel}}
  baseline-multilabel: {set: {model.task: multilabel, model.prototypes: false}}
  proto-benchmark-dice: {set: {loss.dice_form: benchmark}, seeds: [0]}
  proto-diversity: {set: {loss.diversity: 0.5}, seeds: [0]}
  proto-reseed: {set: {train.reseed_dead: true}, seeds: [0]}
tables:
  headline: [baseline, proto]
  pa: [proto-pa1, proto, proto-pa5]
  backbones: [baseline, proto, baseline-dgcnn, proto-dgcnn]
  multilabel: [baseline-multilabel, proto-multilabel]
  ablations: [proto, proto-benchmark-dice, proto-diversity, proto-reseed]
