"""Example pairs shipped with the package (`amr.examples`): each folder holds source.npy,
target.npy (float32, metres), the ground truth T_target_source.txt and a README. The viewer
(GET /viewer) offers them; tests and the README's quick start use them."""
