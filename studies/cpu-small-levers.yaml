description: >
  Levers for issue 8 measured after the cpu-small study, at its budget (the cpu-small preset,
  16 epochs on all 800 training shapes, 3 seeds; selection on the 10 % holdout carved from the
  training split, every table number on val): proto is xpoint 0.4.6's recipe, exactly the
  cells studies/cpu-small.yaml had then (the same commands; they were copied in rather than
  trained again; every cell here runs with train.head_epochs 0, which the preset did not
  have then; since xpoint 0.4.7 the recipe is proto-head); proto-add-on-mlp (xpoint 0.4.4) adds a residual block after the add-on's
  linear map (model.add_on_hidden: 128, started switched off), so the tied last layer can bend
  the latent space where a linear map cannot; proto-purity-half (xpoint 0.4.4) weighs the
  purity term 0.5 instead of 1, a point between the recipe and proto-no-purity on the trade of
  purity against ranking; proto-purity-tenth (xpoint 0.4.5) weighs it 0.1, where the term
  (times the tie's 100) is of the order of the task loss rather than far above it;
  proto-distill-10 and proto-distill-100 (xpoint 0.4.5) keep the recipe's purity term and add
  a self-distillation term to the tied last layer (train.last_layer_distill: the KL divergence
  of the phase's predictions from the model's own at its start), at 10 and 100 (the tie's
  weight), so that the add-on can make the prototypes pure while the class scores keep their
  ranking; proto-tied (xpoint 0.4.6) adds the tied joint phase after the push
  (train.tied_epochs: 2 epochs of the whole network at lr 2e-4 while every pushed anchor is
  its source point's feature through the whole network, with the soft support purity at 1,
  train.tied_purity), then the recipe's tied last layer again; proto-head (xpoint 0.4.7) adds
  20 epochs of the head alone after the recipe's tied last layer (train.head_epochs), on the
  final activations, which that phase cannot move. Kept apart from studies/cpu-small.yaml so that one still finishes in
  about an hour on two cores. Run with
  `OMP_NUM_THREADS=1 xpoint study studies/cpu-small-levers.yaml --out runs/study-cpu-small-levers --jobs 2`.
data: data/synth
make_data: {train: 800, val: 200, seed: 0}
preset: cpu-small
set:
  train.val_every: 0          # val is evaluated once, on best.pt (over the annotated points)
  train.head_epochs: 0        # every lever here is read against 0.4.6's recipe (no head phase)
seeds: [0, 1, 2]
threads: 1
audit: {shapes: 100, stability: false}
variants:
  proto: {}
  proto-add-on-mlp: {set: {model.add_on_hidden: 128}}
  proto-purity-half: {set: {train.last_layer_purity: 0.5}}
  proto-purity-tenth: {set: {train.last_layer_purity: 0.1}}
  proto-distill-10: {set: {train.last_layer_distill: 10.0}}
  proto-distill-100: {set: {train.last_layer_distill: 100.0}}
  proto-tied: {set: {train.tied_epochs: 2, train.tied_purity: 1.0}}
  proto-head: {set: {train.head_epochs: 20}}
tables:
  ablations: [proto, proto-add-on-mlp, proto-purity-half, proto-purity-tenth, proto-distill-10, proto-distill-100, proto-tied, proto-head]
