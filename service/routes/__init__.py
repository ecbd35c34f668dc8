"""HTTP routers: one file per area; `service.app` mounts them."""
