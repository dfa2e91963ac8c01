"""Corpus curation: statistics of a dataset's language (`stats`), recipes of steps that choose which descriptions
training reads (`curate`), and the selections they write beside the shards, which never change (`selection`).

Every step works on one scene's descriptions at a time (`scene_batch.SceneBatch`), so a recipe runs a scene per
call of any engine's mapper. The steps live in `steps/`, one module a step, grouped by kind; recipes are YAML
data (`recipes/`).
"""
