"""The planshift HTTP service (FastAPI).  ``service.main.create_app`` / ``service.main.serve``."""
