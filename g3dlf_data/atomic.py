"""Atomic file writes (local: temporary name, fsync, rename; object storage: one complete upload).

The implementation lives in `g3dlf_data.storage`, the one storage layer; this module names the
atomic-write part of it for the callers that need only that.
"""

from g3dlf_data.storage import TMP_SUFFIX, atomic_path, atomic_write_bytes, atomic_write_text, remove_partials, temp_path_for

__all__ = ["TMP_SUFFIX", "atomic_path", "atomic_write_bytes", "atomic_write_text", "remove_partials", "temp_path_for"]
