"""The floor every layer stands on: errors, data types, the configs' base, sequences, state files,
atomic writes, trajectory formats, timing and logging. It imports nothing else of keyplaces."""
