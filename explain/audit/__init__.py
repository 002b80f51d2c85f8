"""Prototype audits: plain metric functions with precise point-set definitions, and `audit_model`.

Modules by concept (each states its definitions in its docstring):

- `support`: support sets R_j(x) (top-k activated points), regions G_a(x), top-K shapes.
- `purity`: label-aligned purity, best affordance, part purity, energy, effective support.
- `specificity`: class specificity of the head weights.
- `stability`: consistency and stability under jitter, resampling and rotation.
- `redundancy`: duplicate prototypes (same source, near-identical (anchor, mu, sigma)), dead ones.
- `faithfulness`: deletion / insertion curves and the suppression test.
- `run`: `audit_model(model, dataset, ...) -> AuditResult`.
"""

from xpoint.explain.audit.faithfulness import (
    curve_area,
    deletion_insertion,
    evidence_scores,
    summarise_curves,
    suppression_drops,
)
from xpoint.explain.audit.purity import (
    activation_energy,
    effective_support,
    part_purity,
    prototype_purity,
    purity_table,
    support_purity,
)
from xpoint.explain.audit.redundancy import (
    anchor_duplicate_pairs,
    duplicate_clusters,
    source_duplicate_pairs,
    win_counts,
)
from xpoint.explain.audit.run import (
    TABLE_COLUMNS,
    AuditResult,
    AuditThresholds,
    audit_model,
    check_thresholds,
)
from xpoint.explain.audit.specificity import class_specificity
from xpoint.explain.audit.stability import (
    PERTURBATIONS,
    StabilityAccumulator,
    consistency_indicator,
    consistency_scores,
    jaccard,
)
from xpoint.explain.audit.support import (
    TopKShapes,
    assigned_classes,
    class_masks,
    support_fractions,
    support_indices,
    support_mask,
    support_size,
)

__all__ = [
    "TABLE_COLUMNS",
    "AuditResult",
    "AuditThresholds",
    "audit_model",
    "check_thresholds",
    "PERTURBATIONS",
    "StabilityAccumulator",
    "TopKShapes",
    "activation_energy",
    "anchor_duplicate_pairs",
    "assigned_classes",
    "class_masks",
    "class_specificity",
    "consistency_indicator",
    "consistency_scores",
    "curve_area",
    "deletion_insertion",
    "duplicate_clusters",
    "effective_support",
    "evidence_scores",
    "jaccard",
    "part_purity",
    "prototype_purity",
    "purity_table",
    "source_duplicate_pairs",
    "summarise_curves",
    "support_fractions",
    "support_indices",
    "support_mask",
    "support_purity",
    "support_size",
    "suppression_drops",
    "win_counts",
]
