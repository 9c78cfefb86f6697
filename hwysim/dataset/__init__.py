"""The imitation dataset: raw per-step records of the expert, their processing, sharded columnar storage."""
