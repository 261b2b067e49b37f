"""Rerun recordings: the schema (entity paths, blueprint) and the writer, a sink below the sessions."""
