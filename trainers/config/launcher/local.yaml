# Every (seed, method) job in this process, one after the other.
name: local
