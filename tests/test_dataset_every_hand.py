"""Every bundled hand validates functional grasps on every paper category's generated instance (and, in
``test_dataset_real_objects.py``, on the real YCB mug and drill): one candidate each, of seed 0, at an index measured
to pass, executed and judged in real MuJoCo (force closure, penetration, the lift test, the functional criterion).

:data:`KNOWN` is the first validated candidate index of each (hand, category) on ``<category>_s0000``
(``generate_family(..., 1, seed=0)``); :data:`GAPS` the pairs no template validates yet, with what was measured.
A new bundled hand or paper category must be listed in one of them."""

from __future__ import annotations

import pytest

from server.dataset.judge import run_candidate
from server.dataset.templates import for_hand, get_template, templates_for

PAPER_CATEGORIES = ("bottle", "mug", "drill", "spray_bottle", "flashlight")
HANDS = ("inspire", "hnu", "shadow")

KNOWN: dict[tuple[str, str], int] = {
    ("inspire", "bottle"): 0, ("hnu", "bottle"): 4, ("shadow", "bottle"): 2,
    ("inspire", "mug"): 4, ("hnu", "mug"): 3,
    ("inspire", "drill"): 1, ("hnu", "drill"): 1, ("shadow", "drill"): 1,
    ("inspire", "spray_bottle"): 1, ("hnu", "spray_bottle"): 24, ("shadow", "spray_bottle"): 5,
    ("inspire", "flashlight"): 3, ("hnu", "flashlight"): 4, ("shadow", "flashlight"): 2,
}  # fmt: skip
#: Shadow's mug: 0 of 160 (4 mugs x 40, seed 0), and 0 of 400 over the whole circle of approaches, thumb up or down
#: (docs/dataset.md, "Not yet").
GAPS: dict[tuple[str, str], str] = {("shadow", "mug"): "0/160 measured, no tuning found"}


@pytest.fixture(scope="module")
def family(tmp_path_factory):
    from server.core.config import get_settings
    from server.objects.families import generate_family

    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("UFG_DATA_DIR", str(tmp_path_factory.mktemp("every_hand")))
        get_settings(fresh=True)
        generate_family(list(PAPER_CATEGORIES), 1, seed=0)
        yield
    get_settings(fresh=True)


def test_every_bundled_hand_and_paper_category_is_known_or_a_listed_gap():
    from server.robots import list_hands

    bundled = {h for h in list_hands() if not h.endswith("_left")}
    assert set(HANDS) <= bundled
    assert set(KNOWN) | set(GAPS) == {(h, c) for h in HANDS for c in PAPER_CATEGORIES}
    assert not set(KNOWN) & set(GAPS)


@pytest.mark.parametrize(("hand", "category"), sorted(KNOWN))
def test_a_template_validates_a_functional_grasp(family, hand, category):
    k = KNOWN[(hand, category)]
    templates = templates_for(category)
    name = templates[k % len(templates)].name
    r = run_candidate({"hand": hand, "object": f"{category}_s0000", "seed": 0, "index": k, "template": name})
    assert r["ok"], (hand, category, k, r["reason"])
    t = for_hand(get_template(name), hand)
    rec = r["record"]
    pairs = set(zip(rec["contact_fingers"], rec["contact_parts"], strict=True))
    if t.part is not None:
        assert any(p == t.part and f in t.fingers for f, p in pairs), pairs
    assert not any(p in t.avoid for _, p in pairs), pairs
    assert rec["meta"]["generated"]["template_def"]["tuned_for"] == (hand if t.tuned_for else None)
