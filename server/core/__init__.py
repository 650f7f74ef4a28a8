"""Settings, database engine and authentication shared by the web layer and the worker."""
