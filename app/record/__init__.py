"""Rerun recordings: the schema (entity paths, blueprint), the writer (a sink below the
sessions) and split sets (the names of a recording's parts)."""
