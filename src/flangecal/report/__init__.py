"""flangecal.report"""
