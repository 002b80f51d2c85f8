"""Explain one shape with the shipped example model, from Python.

    python examples/explain_a_shape.py                        # the mug in examples/shapes/
    python examples/explain_a_shape.py SHAPE [--out DIR] [--model MODEL.pt]

Loads the checkpoint (`xpoint.load`), builds an `Explainer` once, explains the shape, prints the
sentence-per-affordance summary and the evidence of the strongest affordance (its prototypes and
the training cases they were projected onto), and writes explanation.json / .png / .html into
`--out` (default: demo-out/explain_a_shape).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import xpoint
from xpoint.explain import summary_text
from xpoint.reports import write_explanation_files

HERE = Path(__file__).resolve().parent


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("shape", nargs="?", default=str(HERE / "shapes" / "mug.npy"))
    parser.add_argument("--model", default=str(HERE / "models" / "xpointnet_pn2_synth.pt"))
    parser.add_argument("--out", default="demo-out/explain_a_shape")
    parser.add_argument("--device", default="auto")
    args = parser.parse_args(argv)

    ckpt = xpoint.load(args.model)
    print(ckpt)
    explainer = xpoint.Explainer(ckpt, device=args.device, top_k=3)
    expl = explainer.explain(args.shape)
    print(summary_text(expl))

    # the evidence, as data: the affordance on most points and its prototypes' training cases
    strongest = max(expl.data["affordances"], key=lambda a: a["fraction"], default=None)
    if strongest is not None:
        share = 100 * strongest["fraction"]
        print(f"\nmost points: {strongest['name']} ({share:.0f}% of them)")
        for proto in strongest["prototypes"]:
            cases = expl.examples.get(proto["prototype"], [])
            like = ", ".join(f"{c.category} {c.shape_id}" for c in cases[:2]) or "not projected"
            print(
                f"  prototype {proto['prototype']}: contribution {proto['contribution']:+.2f}, "
                f"looks like {like}"
            )

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_explanation_files(expl, out)
    print(f"\nwrote {out / 'explanation.html'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
