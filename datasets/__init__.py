"""The corpus format: schema, version, paths, info.json, dataset card, shard writer and reader (issue 4)."""
