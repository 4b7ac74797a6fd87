"""flangecal.metrology"""
