"""The up-axis classifier behind `--up auto`: which of a shape's six axis directions is up.

Models expect +y up (`xpoint.data.orient`), but files come z-up, -y up or on their side. The
xpoint model itself has no evidence for "this side is up" (it was trained with rotations about
+y only; `bench/bench_orientation.py`), so `--up auto` asks a small dedicated network instead:

    from xpoint.orientation.classify import load_up_classifier
    clf = load_up_classifier("examples/models/up_axis_synth.pt")
    choice = clf.choose(points)        # UpChoice: up, probabilities over CANDIDATE_UPS, ...

Modules (import them directly; this package imports nothing, so the CLI stays fast):

- `views`: NumPy re-orientations (the six up directions, yaw, tilt), the candidate views of a
  shape and the training augmentation.
- `net`: `UpScorer`, a PointNet-style network scoring how upright one view is; softmax over a
  shape's six candidate views gives the probabilities.
- `model_file`: the `.pt` file (a dict of primitives and tensors, read with weights_only and
  validated; a bad file is one `CheckpointError` line naming it).
- `classify`: `UpClassifier` / `load_up_classifier`, probabilities for a shape.
- `train`: `train_up_model`, training on the synthetic benchmark's training shapes
  (`examples/make_up_model.py`).
"""
