"""One router per resource; :mod:`service.main` includes them."""
