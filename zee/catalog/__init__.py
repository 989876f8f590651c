"""Action catalogs: their files, custom definitions, actions by name, and where a hand comes from."""
