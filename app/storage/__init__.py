"""The service's SQL storage (db, repository) and its job worker (jobs); the map database is app.mapdb."""
