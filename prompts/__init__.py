"""Jinja prompt templates: the system preamble, the prompt and the target, each with an id, a version and several
phrasings. The header comment of each file declares them: `{#- id: prompt  version: 1  variants: 3 -#}`."""
