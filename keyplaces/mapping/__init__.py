"""The mapping system: the stages composed into one online system (`system`), its configuration
(`config`) and its saved map (`map_state`)."""
