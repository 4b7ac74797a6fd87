"""flangecal.sim"""
