"""Steps that look at the text alone: its length in words and its language."""
