"""``spbtrack validate``: the acceptance check of a site's counts against manual counts or a scene's ground truth."""
