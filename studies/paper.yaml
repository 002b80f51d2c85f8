description: >
  The paper's grid for a GPU: 3 seeds of the prototypical model and its baseline twin with the
  paper's settings (AdamW 1e-3, 25 epochs, batch 96, D 128, 2048 points), the P_a ablation
  (1, 3, 5), the backbones (PointNet++ MSG, DGCNN, PointTransformerV3) and the multi-label task,
  and single-seed ablations of the prototype recipe (as in studies/cpu-small.yaml), on the
  3D-AffordanceNet full-shape split converted with `xpoint data convert` into data/affordancenet
  (train.h5, val.h5). `xpoint study studies/paper.yaml --out runs/study-paper`. Not run in this
  project (no GPU session was lent and the real files cannot be downloaded here).
data: data/affordancenet
preset: paper
device: auto
set:
  train.val_every: 5          # one push, after the last epoch: pushes during training cost more
                              # than they gave at the cpu-small budget (docs/recipe-search.md, run A)
seeds: [0, 1, 2]
audit: {shapes: 200}
variants:
  proto: {}
  baseline: {set: {model.prototypes: false}}
  proto-pa1: {set: {model.prototypes_per_class: 1}}
  proto-pa5: {set: {model.prototypes_per_class: 5}}
  proto-dgcnn: {set: {model.backbone: dgcnn, model.knn: 40}}
  baseline-dgcnn: {set: {model.backbone: dgcnn, model.knn: 40, model.prototypes: false}}
  proto-ptv3: {set: {model.backbone: ptv3}}
  baseline-ptv3: {set: {model.backbone: ptv3, model.prototypes: false}}
  proto-multilabel: {set: {model.task: multilabel}}
  baseline-multilabel: {set: {model.task: multilabel, model.prototypes: false}}
  proto-benchmark-dice: {set: {loss.dice_form: benchmark}, seeds: [0]}
  proto-paper-cluster: {set: {loss.cluster_form: paper}, seeds: [0]}
  proto-head1: {set: {model.head_init: 1.0}, seeds: [0]}
  proto-learnt-mu: {set: {model.learn_mu: true, train.push_refit: class}, seeds: [0]}
  proto-random-anchors: {set: {train.init_anchors: random}, seeds: [0]}
  proto-no-add-on: {set: {model.add_on: false}, seeds: [0]}
  proto-centred-add-on: {set: {model.add_on_centre: true}, seeds: [0]}
tables:
  headline: [baseline, proto]
  pa: [proto-pa1, proto, proto-pa5]
  backbones: [baseline, proto, baseline-dgcnn, proto-dgcnn, baseline-ptv3, proto-ptv3]
  multilabel: [baseline-multilabel, proto-multilabel]
  ablations: [proto, proto-paper-cluster, proto-head1, proto-learnt-mu, proto-random-anchors, proto-no-add-on, proto-centred-add-on, proto-benchmark-dice]
