"""flangecal.robots"""
