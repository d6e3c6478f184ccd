"""Deployment files: a docker-compose file per scenario."""
