"""Built-in `w2vla-train --recipe` files (JSON, one per recipe; see w2vla_core.train.recipe)."""
