"""The runner of `debris-twin run`, its work folder and what it watches while stages work."""
