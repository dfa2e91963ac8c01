"""Steps that shape how much each target or source contributes: a cap per target, a sample per source."""
