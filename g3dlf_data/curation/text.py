"""Text keys the curation steps compare: the normalised text of exact duplicates and the word sets of near ones.

In: an Arrow string array of description texts. Out: `normalised` (case folded, whitespace collapsed, one
trailing full stop dropped) as an Arrow array, and `word_sets` (the lower-cased words of each text, each once,
as CSR arrays of word ids: `WordSets`). Both are Arrow compute kernels end to end, with no Python per text.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

WORD_PATTERN = r"[^\w']+"  # words are runs of letters, digits, underscores and apostrophes


def normalised(texts: pa.Array | pa.ChunkedArray) -> pa.Array:
    """Case folded, runs of whitespace collapsed to one space, trimmed, one trailing full stop dropped."""
    trimmed = pc.utf8_trim_whitespace(pc.utf8_lower(texts))
    collapsed = pc.binary_join(pc.utf8_split_whitespace(trimmed), " ")  # a run of whitespace becomes one space
    stopped = pc.ends_with(collapsed, ".")
    return pc.utf8_rtrim_whitespace(pc.if_else(stopped, pc.utf8_slice_codeunits(collapsed, 0, -1), collapsed))


@dataclass(frozen=True)
class WordSets:
    """Each text's distinct words: text ``i`` holds word ids ``ids[indptr[i]:indptr[i + 1]]``, ascending."""

    indptr: np.ndarray  # int64, len(texts) + 1
    ids: np.ndarray  # int64 word ids, unique within a text

    @property
    def sizes(self) -> np.ndarray:
        return np.diff(self.indptr)


def sorted_distinct(values: np.ndarray) -> np.ndarray:
    """The distinct values, ascending (a sort and a comparison of neighbours: faster than `np.unique`'s hashing
    for the millions of integer keys the curation steps make)."""
    ordered = np.sort(values)
    if len(ordered) < 2:
        return ordered
    return ordered[np.r_[True, ordered[1:] != ordered[:-1]]]


class Words:
    """The lower-cased words of each text, split once (one Arrow regex split), for `sets` and `counts`."""

    def __init__(self, texts: pa.Array | pa.ChunkedArray):
        if isinstance(texts, pa.ChunkedArray):
            texts = texts.combine_chunks()
        words = pc.split_pattern_regex(pc.utf8_lower(texts), WORD_PATTERN)
        lengths = pc.list_value_length(words).to_numpy(zero_copy_only=False).astype(np.int64)
        flat = pc.list_flatten(words)
        self.size = len(texts)
        real = ~pc.equal(flat, "").to_numpy(zero_copy_only=False)  # a leading or trailing separator splits off ""
        self.row = np.repeat(np.arange(len(texts), dtype=np.int64), lengths)[real]
        self.codes = pc.dictionary_encode(flat).indices.to_numpy(zero_copy_only=False).astype(np.int64)[real]

    def counts(self) -> np.ndarray:
        """Words per text (every word, repeats counted): the unit of `text_words` and of the length statistics."""
        return np.bincount(self.row, minlength=self.size).astype(np.int64)

    def sets(self) -> WordSets:
        """Each text's distinct words, by id (ids shared by all texts of one `Words`)."""
        vocabulary = int(self.codes.max()) + 1 if len(self.codes) else 1
        pairs = sorted_distinct(self.row * vocabulary + self.codes)  # (text, word) once each, text-major
        rows, ids = pairs // vocabulary, pairs % vocabulary
        indptr = np.zeros(self.size + 1, dtype=np.int64)
        np.cumsum(np.bincount(rows, minlength=self.size), out=indptr[1:])
        return WordSets(indptr, ids)


def word_sets(texts: pa.Array | pa.ChunkedArray) -> WordSets:
    """The lower-cased word set of every text, by id (ids are shared by all texts of one call)."""
    return Words(texts).sets()


def word_counts(texts: pa.Array | pa.ChunkedArray) -> np.ndarray:
    """Words per text (every word, repeats counted)."""
    return Words(texts).counts()
