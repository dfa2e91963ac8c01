"""Evaluating a model: text queries over a scene (`text_query`), the `g3dlf eval` figures (`evaluate`) and
their report (`eval_report`)."""
