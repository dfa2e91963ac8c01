"""Training the network: the settings and their named presets (`settings`, `presets`), batches from episodes
(`batch`), the CLIP feature cache (`feature_cache`), checkpoints (`checkpoint`), the run log (`run_log`) and the
loop that ties them together and validates with `model.evaluation` (`train`)."""
