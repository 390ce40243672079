"""The analysis's one vocabulary: which tasks, methods and replay families the paper's tables, figures, verdict
and report name, in which order, and under which labels. Every other analysis module imports these; none defines
its own copy, so a table and the figure beside it cannot disagree on what "strict" means or how a family is spelt.

Names of things the spec may use (tasks, methods, cost forms, families) belong to `pgsim.schema.registry`; this
module only says how the analysis groups, orders and labels them (tests/test_tables.py checks it covers the
registry's built-ins).
"""

from __future__ import annotations

from collections.abc import Iterable

# -- tasks and methods -------------------------------------------------------------------------------------------
PAPER_TASKS = ("PushCube-v1", "PullCube-v1", "PokeCube-v1")
"""The paper's three ManiSkill tasks, in its table order; other tasks follow alphabetically."""

PAPER_METHOD_ORDER = ("vanilla", "smooth", "dr", "pg", "pg+dr", "l1", "energy")
"""The built-in methods in the paper's order; overrides (energy@0.02, custom names) follow alphabetically."""

PAPER_METHOD_LABELS = {"vanilla": "Vanilla RL", "smooth": "RL + smoothness", "dr": "Domain randomization",
                       "pg": "PG-SimRL", "pg+dr": "PG-SimRL + domain randomization", "l1": "Action L1",
                       "energy": "Action energy"}
"""Long method names, as the paper's method column spells them (Tables VI, VII, XII-XIV)."""

SHORT_METHOD_LABELS = {"vanilla": "Vanilla", "smooth": "Smooth", "dr": "DR", "pg": "PG", "pg+dr": "PG+DR",
                       "l1": "L1", "energy": "Energy"}
"""Short method names for dense cells, figure legends and axes."""

COST_FORM_LABELS = {"pg": "PG norm", "l1": "L1", "energy": "Energy"}
"""The three compared cost forms named by their cost, as the takeaways of Tables II and III say them."""

ORIGINAL_NON_PG = ("vanilla", "smooth", "dr")
"""The "best original non-PG" candidates (Tables I, XI, Fig. 5): the baselines that existed before action costs."""

COST_FORMS_COMPARED = ("pg", "l1", "energy")
"""The three action-cost forms at the shared lambda (Tables II, IX, X, XII-XV)."""

TABLE_III_COST_FORMS = ("pg", "energy", "l1")
"""The same three forms in Table III's column order (the paper prints PG norm, Energy, L1 wins there)."""

CLIP_REWARD_BASELINES = ("dr", "smooth", "vanilla")
"""The rows Table XXII shows below its CLIP-reward methods, in the paper's order (PG-SimRL heads the table)."""

CLIP_REWARD_TABLE_LABELS = {"pg": "PG-SimRL", "dr": "Domain rand.", "smooth": "Smoothness", "vanilla": "Vanilla PPO"}
"""Table XXII's method names: the paper spells its baselines differently there than in its other tables."""

CHEAP_CONTROL_BASELINES = ORIGINAL_NON_PG + COST_FORMS_COMPARED
"""What the verdict rules out before crediting a method (paper Sec. VI): every cheap control, minus the method."""

LEARNED_SAFETY_METHOD = "pg"
"""PG-SimRL, the paper's learned safety method: the one the report's verdict and bootstrap hold the rest against."""

NOMINAL_LAMBDA = 0.05
"""The shared action-cost coefficient of pg, l1 and energy (Tables II, VIII)."""

# -- replay families ---------------------------------------------------------------------------------------------
STRICT_FAMILIES = ("nominal", "action_ood", "friction_proxy", "true_friction", "restitution", "geometry")
"""The six strict replay families whose wins Table III counts (paper: "nominal strict replay, action-OOD, friction
proxy, true material friction, contact restitution, and dynamic geometry"); also Tables IX, XV and Fig. 4."""

STRICT_SHIFT_FAMILIES = STRICT_FAMILIES[1:]
"""The strict families that shift the simulator: STRICT_FAMILIES without nominal. The verdict's checklist asks for
these under "strict replay families" because its "source success (nominal)" row already covers the nominal
replay; Fig. 4 needs one of them besides nominal to be more than the source column."""

TRUE_DYNAMICS_FAMILIES = ("true_friction", "restitution", "geometry")
"""The families that change explicit physics properties (Table XI, Fig. 5)."""

FAMILY_LABELS = {"nominal": "Nominal replay", "nominal_heldout": "Nominal (held-out draws)",
                 "action_shift": "Action shift", "action_ood": "Action-OOD",
                 "friction_proxy": "Friction proxy", "true_friction": "True friction",
                 "restitution": "Contact restitution", "geometry": "Dynamic geometry"}
"""A family's name in headings, columns and figure axes: Table IX's "Target" names (the paper's)."""

FAMILY_SHORT_LABELS = {"nominal": "Nom.", "action_ood": "Action-OOD", "friction_proxy": "Fric. proxy",
                       "true_friction": "True fric.", "restitution": "Contact", "geometry": "Geom."}
"""Abbreviations for cells that pack a family beside other text (Table XI's target column, Table XV's best row);
a different set from FAMILY_LABELS on purpose: those cells are narrow."""


# -- the visual audit's encoders --------------------------------------------------------------------------------
ENCODER_LABELS = {"clip": "frozen CLIP ViT-B-32", "efficientnet_lite0": "EfficientNet-Lite0 (ImageNet)",
                  "frame_diff": "frame-difference"}
"""An audit encoder (schema.registry.ENCODERS) as the audit's tables, figures and report name it."""


# -- ordering and labels ----------------------------------------------------------------------------------------
def method_rank(name: str) -> tuple[int, str]:
    """Sort key of a method: paper order first, then every other name alphabetically."""
    if name in PAPER_METHOD_ORDER:
        return PAPER_METHOD_ORDER.index(name), ""
    return len(PAPER_METHOD_ORDER), name


def method_order(methods: Iterable[str]) -> list[str]:
    """The distinct methods, paper order first, then overrides (energy@0.02, ...) alphabetically."""
    return sorted(set(methods), key=method_rank)


def task_rank(task: str) -> tuple[int, str]:
    """Sort key of a task: the paper's order first, then every other task alphabetically."""
    if task in PAPER_TASKS:
        return PAPER_TASKS.index(task), ""
    return len(PAPER_TASKS), task


def short_label(method: str) -> str:
    """A method's short name in tables and figures (Vanilla, PG, ...); overrides keep their own name."""
    return SHORT_METHOD_LABELS.get(method, method)


def paper_label(method: str) -> str:
    """A method's long name (Vanilla RL, PG-SimRL, ...); overrides keep their own name."""
    return PAPER_METHOD_LABELS.get(method, method)


def encoder_label(name: str) -> str:
    """An audit encoder's name in titles and columns; an unknown name is shown as it is."""
    return ENCODER_LABELS.get(name, name)
