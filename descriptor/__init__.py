"""The descriptor: facts from logged frames, the number codec and template rendering (issue 4)."""
