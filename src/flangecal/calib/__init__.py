"""flangecal.calib"""
