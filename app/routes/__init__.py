"""One router per resource; :mod:`app.main` mounts them under ``/api/v1``."""
