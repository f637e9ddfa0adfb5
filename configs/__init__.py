"""The configs shiphil ships, installed as the package ``shipbase.configs``
(see pyproject.toml): scenarios/, campaigns/, vessels/ and can/ (the DBC).
Found by shipbase.resources, never by a path relative to the code."""
