"""Steps that choose by label: which sources and which granularities a selection holds."""
