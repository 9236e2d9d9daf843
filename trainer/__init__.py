"""The reference baseline: the joint token encoder, the base driving model and the LM with multi-modal prefix
tokens, trained from a PromptDrive corpus by `pd-train`. Needs torch (`pip install "promptdrive[train]"`)."""
