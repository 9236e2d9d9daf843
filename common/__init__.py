"""What the stages share, and nothing else: errors, output folders and atomic writes, the job engine, hashing and
the hashed draw, and the definitions two stages must agree on (docs/design.md section 2). It imports nothing of
the project; every stage may import it."""
