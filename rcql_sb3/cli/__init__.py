"""Command-line tools: ``rcql-train``, ``rcql-evaluate``, ``rcql-plot``, ``rcql-collect``."""
