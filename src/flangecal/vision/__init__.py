"""flangecal.vision"""
