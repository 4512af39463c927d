all:
	@echo "firmware: nothing yet"
clean:
	@true
