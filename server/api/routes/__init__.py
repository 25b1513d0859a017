"""Thin route modules: parse the request, check the role, call the module that does the work, shape the reply."""
