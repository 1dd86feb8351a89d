"""Scale-out on Ray (the client's ``ray`` extra): distributed SAC (:mod:`.train`)."""
