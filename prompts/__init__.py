"""Jinja prompt templates with ids and versions (issue 4)."""
