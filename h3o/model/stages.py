"""The names of ``H3ONet``'s stages, torch-free, so that a command's parser can offer them as choices."""

from __future__ import annotations

STAGES = ("backbone", "lifter", "occ_head")
"""The stages of ``H3ONet`` (its submodules, in forward order), which the bench times and
``trainer.compile`` compiles one by one."""


def check_stages(stages, key: str) -> None:
    """A ValueError naming ``key`` when ``stages`` names a stage that is not one of ``STAGES``."""
    unknown = sorted(set(stages) - set(STAGES))
    if unknown:
        raise ValueError(f"{key}: unknown stage(s) {unknown}; the stages are {list(STAGES)}")
