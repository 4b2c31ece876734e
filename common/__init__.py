"""What every room shares and no room owns: the input error, the BLAS thread pin."""
