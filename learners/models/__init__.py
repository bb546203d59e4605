"""The paper's models as stacked-seed torch modules (see :mod:`learners.models.base`)."""

from learners.models.base import SeedDynamics, StackedDynamics, StackedModel

__all__ = ["SeedDynamics", "StackedDynamics", "StackedModel"]
