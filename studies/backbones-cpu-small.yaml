description: >
  The three backbones of the paper, each prototypical and as its baseline twin, on the synthetic
  benchmark, 1 seed, sized so the whole grid trains, evaluates and audits in about 20 minutes
  with `--jobs 1` at one torch thread on this project's loaded 2-core machine: PointNet++ SSG
  (the cpu-small preset), DGCNN (cpu-small with model.backbone dgcnn) and PointTransformerV3
  (the ptv3-cpu-small preset: four thin stages, 0.05 grid, 128-voxel patches), all at 512
  points on the first 160 training shapes (144 train + 16 selection holdout) for 6 epochs; val =
  all 200 val shapes over their 2048 annotated points. A small budget: it shows that every
  backbone trains, projects and audits in both configurations and how they compare at this
  size, not the backbones' ranking at the paper's scale. Run with
  `OMP_NUM_THREADS=1 xpoint study studies/backbones-cpu-small.yaml --out runs/study-backbones`.
data: data/synth
make_data: {train: 800, val: 200, seed: 0}
preset: cpu-small
set:
  data.max_train_shapes: 160
  train.epochs: 6
  train.val_every: 0          # val is evaluated once, on best.pt (over the annotated points)
seeds: [0]
threads: 1
audit: {shapes: 50, stability: false}
variants:
  pn2-proto: {}
  pn2-baseline: {set: {model.prototypes: false}}
  dgcnn-proto: {set: {model.backbone: dgcnn}}
  dgcnn-baseline: {set: {model.backbone: dgcnn, model.prototypes: false}}
  ptv3-proto: {preset: ptv3-cpu-small}
  ptv3-baseline: {preset: ptv3-cpu-small, set: {model.prototypes: false}}
tables:
  backbones: [pn2-baseline, pn2-proto, dgcnn-baseline, dgcnn-proto, ptv3-baseline, ptv3-proto]
