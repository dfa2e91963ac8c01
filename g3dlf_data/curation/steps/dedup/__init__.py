"""Duplicate removal: the same text twice (`exact`), and near-identical statements of one fact (`near`)."""
