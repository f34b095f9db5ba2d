"""Pipelines that chain the stages: `generate` (scene -> plan -> execution -> rubric -> dataset)."""

from datafarm.pipeline.generate import GenerateConfig, GenerateSummary, attempt, generate

__all__ = ["GenerateConfig", "GenerateSummary", "attempt", "generate"]
